r"""``jaxtvfc paper``: reproduce the paper's figures, Table I and a claim-by-claim report.

Pipeline (host side; the numerics are :func:`jaxtvfc.engine.run_batch`):

1. Load every case of ``sweeps/paper/*.toml`` (:data:`CASES` says which figure/table each serves).
2. Group the cases by :class:`~jaxtvfc.config.Config` (one compiled kernel each) and run every group
   in ONE :func:`~jaxtvfc.engine.run_batch` call: noisy cases over ``seeds`` keys (common random
   numbers: seed s is the same key in every case, so paired differences are meaningful),
   deterministic (noise-free) cases over one key. Trajectories are recorded every 0.1 s.
3. Attack-free cases that equal the attack-free *twin* of an attacked case (same Config, same keys:
   the twin sees the same noise) take their trajectories from that twin's ``index_ref``; their
   summary is the kernel's own, from the twin's Params (:func:`jaxtvfc.attacks.attack_free`) run
   as rows of the same group (the metrics over every step, not rebuilt from the 0.1 s records),
   except the metrics measured against the twin, which are 0 by definition.
4. Write figures (PNG + PDF), Table I, Monte Carlo tables (mean, 95 % interval of the mean and the
   2.5-97.5 % spread over seeds of every metric), ``REPORT.md`` (claims vs numbers) and, last,
   ``run_info.json`` (timings, versions, git revision).

Every number in the outputs is computed in this run; the only literals are the paper's own values
(Table I, quoted for comparison) and the claims' wording.

Reliability (:mod:`jaxtvfc.io`):

* **Resume.** The compiled groups are the items of one resumable session
  (:mod:`jaxtvfc.sweep.session`, the one ``jaxtvfc sweep`` and the sensitivity sweep run
  through) in ``<out>/.partial/``: its ``manifest.json`` and one ``chunks/chunk-NNNNNN.npz`` per
  finished group (the group's raw summary and trajectory arrays, written atomically, carrying the
  run's hash: a hash of every group's case files, Config, seeds, precision, JAX/jaxlib versions and
  jaxtvfc's source). A rerun into the same directory loads the finished groups and runs the
  others (a state of another run is cleared); the figures and tables are assembled from the raw
  arrays at the end, so an interrupted-and-resumed run writes the same bytes as an uninterrupted
  one. A ``KeyboardInterrupt`` ends the session ``interrupted`` and raises
  :class:`jaxtvfc.sweep.session.Interrupted` (the CLI exits 130). ``.partial`` is removed once the
  run is complete.
* **Complete = run_info.json.** It is removed first and written last; every file is written to a
  temporary name and renamed; figures carry no dates. Timings live only in ``run_info.json``
  (``REPORT.md`` has none), so a rerun leaves every other file byte-identical.
* **No clobbering.** ``--quick`` writes to ``results/quick/paper`` by default and refuses a
  directory that holds a full run (its ``run_info.json`` says ``quick: false``) unless ``--force``.
* **Checked first.** ``--seeds`` and the memory the groups need (:mod:`jaxtvfc.resources`, against
  ``--memory`` or the machine's available memory) are checked, and ``--out`` is probed writable,
  before anything is compiled.

The XLA persistent compilation cache is off by default (:func:`jaxtvfc.resources.enable_compile_cache`:
``JAXTVFC_XLA_CACHE=1`` turns it on, keyed by this CPU); the wall time of a cold and a warm run is
reported in ``run_info.json`` / ``docs/paper.md``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np

from jaxtvfc import io as _io

from jaxtvfc.analysis.paper_cases import (  # noqa: F401  (the cases and statistics, re-exported)
    CASES, METRICS, PAPER_TABLE1, PAPER_TABLE1_NOR_INTEGRAL, SWEEPS, TABLE1_ROWS, TWIN_METRICS, Case, fmt_ci,
    kappa_recovery, load_cases, mc_stats, metric_table, window_mask, xi_growth_rate,
)
from jaxtvfc.analysis.paper_claims import CLAIMS, Claim, Evidence, claims, growth_fit  # noqa: F401
from jaxtvfc.analysis.paper_report import (  # noqa: F401
    READINGS, table1_markdown, table1_reference_rows, table1_rows, write_report, write_tables,
)

DEFAULT_OUT = "results/paper"
QUICK_OUT = "results/quick/paper"  # gitignored: a smoke test never overwrites the committed results
PARTIAL = ".partial"  # the resume state of an unfinished run (a jaxtvfc.sweep.session directory)


def _enable_cache() -> Optional[str]:
    """The persistent compilation cache as ``JAXTVFC_XLA_CACHE`` says (off by default)."""
    from jaxtvfc.resources import enable_compile_cache

    return enable_compile_cache()


def _groups(scenarios: dict) -> list:
    """``[(cfg, [Case, ...]), ...]``: the cases grouped by Config, in :data:`CASES` order; a twin
    case joins its attacked case's group (after the attacked cases of the first groups, so that
    those keep their rows)."""
    groups: dict = {}
    for c in CASES:
        if c.twin_of is None:
            groups.setdefault(scenarios[c.name].config, []).append(c)
    for c in CASES:
        if c.twin_of is not None:
            groups[scenarios[c.twin_of].config].append(c)
    return list(groups.items())


def _case_params(scenarios: dict, c: Case):
    """The Params a case's rows run: its own, or for a twin case its attacked case's attack-free twin."""
    from jaxtvfc.attacks import attack_free

    return scenarios[c.name].params if c.twin_of is None else attack_free(scenarios[c.twin_of].params)


def _spans(cases, seeds: int) -> tuple[list, int]:
    """Each case's ``(name, start, stop)`` rows in its group's batch, and the batch size."""
    spans, n_rows = [], 0
    for c in cases:
        n = seeds if c.noisy else 1
        spans.append((c.name, n_rows, n_rows + n))
        n_rows += n
    return spans, n_rows


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """SHA-256 of jaxtvfc's own source files (a code change invalidates stored group results)."""
    import jaxtvfc

    root = Path(jaxtvfc.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root)
        if rel.parts[0] in ("analysis", "data"):
            continue
        h.update(str(rel).encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def group_key(cfg, cases, seeds: int) -> str:
    """What a group's results depend on, hashed: case files, Config, seeds, precision, versions, code."""
    import jax
    import jaxlib

    doc = dict(config=repr(cfg), cases=[[c.name, c.noisy, _io.file_digest(SWEEPS / f"{c.name}.toml")] for c in cases],
               seeds=seeds, x64=bool(jax.config.read("jax_enable_x64")), jax=jax.__version__,
               jaxlib=jaxlib.__version__, code=_code_digest())
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:20]


def _run_group(scenarios: dict, seeds: int, cfg, cases) -> dict:
    """One group's rows in one ``run_batch`` call: its raw summary and trajectory arrays
    (``summary.<field>``, ``traj.<field>``, ``wall_s``), as one session item."""
    import jax.numpy as jnp

    from jaxtvfc.engine import run_batch, seed_keys, stack_params

    spans, _ = _spans(cases, seeds)
    ps, keys = [], []
    for c, (_, a, b) in zip(cases, spans):
        ps += [_case_params(scenarios, c)] * (b - a)
        keys.append(seed_keys(0, b - a))
    every = max(1, int(round(0.1 / cfg.dt)))
    t0 = time.perf_counter()
    res = run_batch(cfg, stack_params(ps), jnp.concatenate(keys), record_every=every)
    out = {f"summary.{k}": np.asarray(v) for k, v in res.summary._asdict().items()}
    out |= {f"traj.{k}": np.asarray(v) for k, v in res.trajectory._asdict().items()}
    out["wall_s"] = np.asarray(round(time.perf_counter() - t0, 2))
    return out


def _unpack(item: dict) -> tuple[dict, dict, dict]:
    """``(summary, traj, meta)`` of a stored group."""
    summ = {k.split(".", 1)[1]: v for k, v in item.items() if k.startswith("summary.")}
    traj = {k.split(".", 1)[1]: v for k, v in item.items() if k.startswith("traj.")}
    return summ, traj, dict(wall_s=float(item["wall_s"]))


def _run_session(scenarios: dict, seeds: int, groups: list, parts: Path, log) -> tuple[dict, set]:
    """Every group through one resumable session in ``parts`` (:mod:`jaxtvfc.sweep.session`, NPZ
    items, two groups at a time: XLA compiles one program on one core, so overlapping the groups'
    compiles uses both; results do not depend on the order). A state of another run (other case
    files, code, seeds or precision) is cleared. Returns the raw groups and the resumed indices."""
    from jaxtvfc.sweep import session

    keys = [group_key(cfg, cases, seeds) for cfg, cases in groups]
    run_hash = hashlib.sha256(json.dumps(keys).encode()).hexdigest()[:20]
    items = [dict(index=gi, group=gi, start=0, stop=_spans(cases, seeds)[1]) for gi, (_, cases) in enumerate(groups)]
    rd = session.RunDir(parts, fmt=session.NPZ)
    manifest = session.begin(rd, session.open_run(rd, run_hash, restart=True), items, lambda: _io.new_manifest(
        "paper", spec_hash=run_hash, groups=keys, chunk_size=None, chunks=items, sessions=[]))
    s = session.Session(rd, manifest, run_hash, items, devices=None)
    if s.done:
        log(f"  resuming: {len(s.done)} of {len(groups)} groups already done ({parts})")
    raw = {gi: _unpack(item) for gi, item in zip(sorted(s.done), rd.read_items(s.done))}

    def on_done(item: dict, value: dict) -> None:
        gi = item["index"]
        raw[gi] = _unpack(value)
        cfg, cases = groups[gi]
        log(f"  [{len(raw)}/{len(groups)}] {cfg.mode.value:8s} dim={cfg.dim} steps={cfg.n_steps:6d} "
            f"batch={item['stop']:3d} {raw[gi][2]['wall_s']:6.1f} s  ({', '.join(c.name for c in cases)})")

    with s.running():
        s.run(lambda item: _run_group(scenarios, seeds, *groups[item["index"]]), workers=2, on_done=on_done)
        s.check_complete()
        s.complete()
    return raw, set(s.done)


def _derive_twins(results: dict) -> None:
    """Attack-free cases: the twin's trajectories, the kernel's summary (in place)."""
    for c in CASES:
        if c.twin_of is None:
            continue
        src = results[c.twin_of]
        tr = dict(src["traj"])
        tr["index"] = tr["index_ref"]
        for k in ("kl", "beta", "kappa_g", "xi", "position", "gps", "estimate", "command", "accepted"):
            tr.pop(k, None)  # the twin's internals are not recorded
        tr["attack_active"] = np.zeros_like(src["traj"]["attack_active"])
        own = results[c.name]["summary"]
        # The case is its own reference: the metrics relative to the twin are 0 (recovered: 1) by
        # definition; the kernel's ratio 1 - I/I_ref would read as rounding noise (~1e-18).
        zeros = np.zeros_like(own["restoration"])
        summ = dict(modified_restoration=zeros, restoration=zeros, time_to_recover=zeros,
                    recovered=np.ones_like(own["recovered"]))
        summ |= {k: own[k] for k in TWIN_METRICS if k not in summ}
        results[c.name] = dict(summary=summ, traj=tr, derived=c.twin_of)


def run_groups(scenarios: dict, seeds: int, log=print, parts: Optional[Path] = None):
    """Run every non-derived case, one ``run_batch`` call per Config (two groups at a time).

    Args:
        scenarios: case name -> Scenario.
        seeds: Monte Carlo seeds per noisy case.
        log: progress lines.
        parts: the run's resume state (a :mod:`jaxtvfc.sweep.session` directory: each finished
            group is stored there and, on a rerun, read back instead of being recomputed);
            ``None``: a temporary one, removed after.

    Returns:
        ``{case: {"summary": dict of (S, ...) arrays, "traj": dict of (S, T, ...) arrays}}`` and a
        list of per-group timing records (in group order).

    Raises:
        jaxtvfc.sweep.session.Interrupted: a ``KeyboardInterrupt`` arrived (the finished groups
            are kept in ``parts``).
    """
    import tempfile

    groups = _groups(scenarios)
    if parts is None:
        with tempfile.TemporaryDirectory(prefix="jaxtvfc-paper-") as tmp:
            raw, resumed = _run_session(scenarios, seeds, groups, Path(tmp), log)
    else:
        raw, resumed = _run_session(scenarios, seeds, groups, parts, log)
    results, timing = {}, []
    for gi, (cfg, cases) in enumerate(groups):
        summ, traj, meta = raw[gi]
        spans, batch = _spans(cases, seeds)
        timing.append(dict(group=[c.name for c in cases], mode=cfg.mode.value, dim=cfg.dim, dt=cfg.dt,
                           n_steps=cfg.n_steps, batch=batch, wall_s=meta["wall_s"], resumed=gi in resumed))
        for name, a, b in spans:
            results[name] = dict(summary={k: v[a:b] for k, v in summ.items()},
                                 traj={k: v[a:b] for k, v in traj.items()})
    _derive_twins(results)
    return results, timing


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def check_memory(scenarios: dict, seeds: int, memory: Optional[int] = None) -> list[str]:
    """Refuse (on ``--seeds``) a run whose groups would not fit in memory; returns warnings.

    Every group's recorded trajectories stay in memory until the figures are drawn; the two
    groups running at a time also hold their device buffers and scan carries.
    """
    from jaxtvfc import resources

    kept, transient, records, rec_bytes = 0, [], 0, 0
    for cfg, cases in _groups(scenarios):
        _, batch = _spans(cases, seeds)
        every = max(1, int(round(0.1 / cfg.dt)))
        est = resources.estimate_memory(cfg, scenarios[cases[0].name].params, record_every=every, batch=batch, copies=1)
        kept += est.trajectory
        transient.append(est.trajectory + est.carry)
        records, rec_bytes = max(records, est.records), max(rec_bytes, est.record_bytes)
    running = sum(sorted(transient)[-2:])
    total = resources.MemoryEstimate(records=records, record_bytes=rec_bytes, trajectory=kept + running, carry=0,
                                  batch=seeds, detail=f"every group's records at {seeds:,} seeds, kept for the "
                                  "figures, plus the two groups running")
    return resources.check_memory(total, memory=memory, record_field=None, batch_field="--seeds", batch=seeds)


def _resolve_out(args, quick: bool) -> Path:
    out = getattr(args, "out", None)
    return Path(out if out else (QUICK_OUT if quick else DEFAULT_OUT))


def _refuse_clobber(out: Path, quick: bool, force: bool) -> None:
    """A --quick run does not overwrite a full run's outputs unless forced."""
    if not quick or force or not (out / _io.MANIFEST).is_file():
        return
    try:
        previous = json.loads((out / _io.MANIFEST).read_text())
    except (OSError, ValueError):
        return
    if previous.get("quick") is False:
        raise _io.OutputError("--out", f"{out} holds a full run (run_info.json: quick = false); a --quick run "
                              f"would overwrite it with smoke-test numbers: choose another --out (the default "
                              f"for --quick is {QUICK_OUT}) or pass --force")


def run(args, log=print) -> dict:
    """Run everything and write the outputs; returns the in-memory results (used by the tests).

    ``args``: ``out``, ``quick``, ``seeds``, and optionally ``memory`` (text such as ``"8GiB"``),
    ``force``, ``quiet``.
    """
    from jaxtvfc import resources
    from jaxtvfc.analysis import paper_plots
    from jaxtvfc.errors import ScenarioError

    t_start = time.perf_counter()
    quick = bool(getattr(args, "quick", False))
    seeds = getattr(args, "seeds", None)
    if seeds is not None and (isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1):
        raise ScenarioError("--seeds", f"must be an integer >= 1, got {seeds!r}")
    seeds = seeds or (2 if quick else 32)
    memory = getattr(args, "memory", None)
    memory = resources.parse_size(memory) if memory is not None else None
    if getattr(args, "quiet", False):
        log = lambda *a, **k: None  # noqa: E731
    out = _resolve_out(args, quick)
    _io.check_out_dir(out, create=False)
    _refuse_clobber(out, quick, bool(getattr(args, "force", False)))
    cache = _enable_cache()  # before the first compilation (JAX decides once whether a cache is used)
    scenarios = load_cases(quick)
    for w in check_memory(scenarios, seeds, memory):
        print(f"WARNING: {w}")
    out = _io.check_out_dir(out)
    _io.begin_outputs(out)  # from here on the directory is incomplete until run_info.json is back
    parts = out / PARTIAL
    log(f"jaxtvfc paper: {'quick' if quick else 'full'} run, {seeds} seeds per noisy case -> {out}")
    t0 = time.perf_counter()
    results, timing = run_groups(scenarios, seeds, log=log, parts=parts)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows = metric_table(results)
    write_tables(out, scenarios, results, rows)
    fit = growth_fit(scenarios, results)
    figs = paper_plots.write_all(out, scenarios, results, fit)
    claim_list = claims(scenarios, results, fit)
    p4 = scenarios["sim_res_unstable_none"].params
    info = dict(
        command="paper", quick=quick, seeds=seeds, groups=timing,
        growth_fit=dict(predicted=fit["predicted"], mean=fit["mean"], n=fit["n"], rel_err=fit["rel_err"],
                        kgca=float(p4.kappa_g[3]) * float(p4.attack_ca[3])),
    )
    write_report(out, scenarios, results, rows, claim_list, figs, info)
    wall = time.perf_counter() - t_start
    info.update(wall_s=round(wall, 1), simulate_s=round(t_sim, 1), outputs_s=round(time.perf_counter() - t0, 1),
                compilation_cache=cache, cpu_count=os.cpu_count(), load_avg=list(os.getloadavg()))
    # The manifest core of jaxtvfc.io (format, command, times, provenance), written last.
    _io.write_manifest(out / _io.MANIFEST, _io.finish_manifest(_io.new_manifest(**info)))
    _rmtree(parts)
    log(f"done in {wall:.1f} s ({t_sim:.1f} s simulating); report: {out / 'REPORT.md'}")
    return dict(scenarios=scenarios, results=results, rows=rows, claims=claim_list, info=info, figures=figs, fit=fit)


def _rmtree(path: Path) -> None:
    """Remove the resume state of a completed run."""
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def main(args) -> int:
    """``jaxtvfc paper`` entry point (float64 is enabled by the CLI before this is imported)."""
    run(args)
    return 0
