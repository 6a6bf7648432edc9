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

import dataclasses
import functools
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Optional

import numpy as np

from jaxtvfc import io as _io
from jaxtvfc import io as _resources

#: The paper's scenario files: ``sweeps/paper`` in a checkout, package data in a wheel.
SWEEPS = _resources.sweeps_dir() / "paper"

#: Table I of the paper (Scenario 1, experiments), Rbar_s^exp in percent.
PAPER_TABLE1 = {
    "exp_s1_normal": 0.0,
    "exp_s1_additive_none": 23.78,
    "exp_s1_additive_clgain": 8.48,
    "exp_s1_add_unstable_clgain": 8.99,
}
PAPER_TABLE1_NOR_INTEGRAL = 24.61  # caption of Table I: int_15^40 Nor(I) dt

TABLE1_ROWS = [
    ("exp_s1_normal", "Normal (attack-free)", "-"),
    ("exp_s1_additive_none", "Additive attack at t_a1 = 15 s", "No"),
    ("exp_s1_additive_clgain", "Additive attack at t_a1 = 15 s", "Yes"),
    ("exp_s1_add_unstable_clgain", "Additive at t_a1 = 15 s + unstable at t_a4 = 20 s", "Yes"),
]


@dataclasses.dataclass(frozen=True)
class Case:
    """One case of the reproduction.

    Attributes:
        name: TOML stem in ``sweeps/paper``.
        figure: which figure / table of the paper it serves.
        noisy: Monte Carlo over seeds (else one noise-free run).
        twin_of: attack-free case whose trajectories are read from the twin of this attacked case;
            its summary comes from the twin's Params run as rows of the attacked case's group.
    """

    name: str
    figure: str
    noisy: bool = True
    twin_of: Optional[str] = None


CASES = [
    Case("sim_fig3a_no_attack", "Fig. 3a", False, twin_of="sim_fig3b_hybrid1"),
    Case("sim_fig3b_hybrid1", "Fig. 3b, Fig. 4 left", False),
    Case("sim_fig4l_additive1", "Fig. 4 left", False),
    Case("sim_fig4r_add1_hybrid4", "Fig. 4 right", False),
    Case("sim_fig4r_add1_unstable4", "Fig. 4 right", False),
    *[
        Case(f"sim_res_{k}_{m}", "Figs. 9-12")
        for k in ("unstable", "uhybrid")
        for m in ("none", "cl", "cl_gain")
    ],
    *[
        c
        for suf in ("", "_real", "_dist")
        for c in (
            Case(f"exp_s1_normal{suf}", "Table I, Fig. 13", twin_of=f"exp_s1_additive_none{suf}"),
            Case(f"exp_s1_additive_none{suf}", "Table I, Fig. 13"),
            Case(f"exp_s1_additive_clgain{suf}", "Table I, Fig. 13"),
            Case(f"exp_s1_add_unstable_clgain{suf}", "Table I, Fig. 13"),
        )
    ],
    Case("exp_s2_normal", "Figs. 14-15", twin_of="exp_s2_add_unstable_clgain"),
    Case("exp_s2_add_unstable_clgain", "Figs. 15-16"),
]

METRICS = [
    "modified_restoration",
    "restoration",
    "time_to_recover",
    "recovered",
    "min_index",
    "mean_index_window",
    "restoration_window",
    "false_alarm_rate",
    "diverged",
    "diverged_time",
]
# An attack-free case reports these (no false-alarm rate: its table cell is "-"); those measured
# against the twin are 0 by definition, the others are the kernel's.
TWIN_METRICS = [m for m in METRICS if m != "false_alarm_rate"]


DEFAULT_OUT = "results/paper"
QUICK_OUT = "results/quick/paper"  # gitignored: a smoke test never overwrites the committed results
PARTIAL = ".partial"  # the resume state of an unfinished run (a jaxtvfc.sweep.session directory)


def _enable_cache() -> Optional[str]:
    """The persistent compilation cache as ``JAXTVFC_XLA_CACHE`` says (off by default)."""
    from jaxtvfc.resources import enable_compile_cache

    return enable_compile_cache()


def load_cases(quick: bool):
    """Load every case's Scenario (quick: horizons cut, see :func:`_quick_scenario`)."""
    import jaxtvfc

    out = {}
    for c in CASES:
        path = SWEEPS / f"{c.name}.toml"
        sc = jaxtvfc.load_scenario(path)
        out[c.name] = _quick_scenario(sc) if quick else sc
    return out


def _quick_scenario(sc):
    """Smoke-test horizons: keep every case and file, shorten the runs (attack windows kept)."""
    cfg = sc.config
    dur = 42.0 if cfg.dim == 2 else 25.0
    if cfg.dt < 0.005:  # realism layer: the 1/600 s base step is the expensive one
        dur = 17.0
    return sc._replace(config=cfg.replace(duration=min(cfg.duration, dur)))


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
# Statistics
# ----------------------------------------------------------------------------------------------


def mc_stats(x) -> dict:
    """Mean, 95 % Student-t interval of the mean (:func:`jaxtvfc.tables.mean_interval`, the one rule
    of every table) and 2.5/97.5 % spread over the finite seeds; one seed: the interval is the mean."""
    from jaxtvfc.tables import mean_interval

    x = np.asarray(x, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return dict(n=0, mean=np.nan, ci_lo=np.nan, ci_hi=np.nan, p2_5=np.nan, p97_5=np.nan)
    m, lo, hi = mean_interval(x) if n > 1 else (x[0],) * 3
    return dict(n=n, mean=float(m), ci_lo=float(lo), ci_hi=float(hi),
                p2_5=float(np.percentile(x, 2.5)), p97_5=float(np.percentile(x, 97.5)))


def fmt_ci(st: dict, scale: int | float = 1.0, digits: int = 3) -> str:
    """``mean [lo, hi]`` (just ``mean`` for one seed)."""
    if st["n"] == 0 or not np.isfinite(st["mean"]):
        return "n/a"
    f = f"{{:.{digits}g}}"
    if st["n"] == 1 or st["ci_hi"] - st["ci_lo"] < 1e-12 * max(1.0, abs(st["mean"])):
        return f.format(st["mean"] * scale)
    return f"{f.format(st['mean'] * scale)} [{f.format(st['ci_lo'] * scale)}, {f.format(st['ci_hi'] * scale)}]"


def metric_table(results: dict) -> list[dict]:
    """Long table: case x metric -> Monte Carlo statistics (plus per-agent detection delays)."""
    rows = []
    for c in CASES:
        r = results[c.name]
        s = r["summary"]
        items = [(m, s[m]) for m in METRICS if m in s]
        if "detection_delay" in s:
            for i in range(s["detection_delay"].shape[1]):
                if np.any(s["detected"][:, i]):
                    d = np.where(s["detected"][:, i], s["detection_delay"][:, i], np.nan)
                    items.append((f"detection_delay_{i + 1}", d))
        for m, v in items:
            rows.append(dict(case=c.name, figure=c.figure, metric=m, **mc_stats(v)))
    return rows


# ----------------------------------------------------------------------------------------------
# Derived quantities used by the claims (also imported by tests/test_paper.py)
# ----------------------------------------------------------------------------------------------


def window_mask(t, t0, t1):
    """Boolean mask of ``t0 <= t < t1``."""
    return (t >= t0) & (t < t1)


def xi_growth_rate(traj: dict, agent: int, t_onset: float, lo: float = 1e-1, hi: float = 1e5):
    r"""Least-squares slope of :math:`\log|\xi_i|` after onset, per seed.

    Fits the records after ``t_onset`` while the run has not diverged and ``lo <= |xi| <= hi``
    (above the noise floor, below the divergence bound).

    Returns:
        ``(slopes (S,), n_points (S,))`` (NaN where fewer than 4 points qualify).
    """
    t = traj["time"][0]
    xi = np.linalg.norm(traj["xi"][:, :, agent, :], axis=-1)
    slopes, counts = [], []
    for s in range(xi.shape[0]):
        ok = (t > t_onset) & ~traj["diverged"][s] & (xi[s] >= lo) & (xi[s] <= hi)
        # keep the first contiguous run of qualifying records
        idx = np.nonzero(ok)[0]
        if idx.size:
            brk = np.nonzero(np.diff(idx) > 1)[0]
            idx = idx[: brk[0] + 1] if brk.size else idx
        counts.append(idx.size)
        if idx.size < 4:
            slopes.append(np.nan)
            continue
        slopes.append(np.polyfit(t[idx], np.log(xi[s, idx]), 1)[0])
    return np.array(slopes), np.array(counts)


def kappa_recovery(traj: dict, agent: int, t_end: float, kappa_max: float, frac: float = 0.9):
    """Time after ``t_end`` until agent's kappa_g is back above ``frac * kappa_max`` (per seed)."""
    t = traj["time"][0]
    k = traj["kappa_g"][:, :, agent]
    out = []
    for s in range(k.shape[0]):
        idx = np.nonzero((t >= t_end) & (k[s] >= frac * kappa_max))[0]
        out.append(t[idx[0]] - t_end if idx.size else np.inf)
    return np.array(out)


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


# ----------------------------------------------------------------------------------------------
# Tables
# ----------------------------------------------------------------------------------------------


def _stat(results, case, metric, scale=1.0, digits=3):
    return fmt_ci(mc_stats(results[case]["summary"][metric]), scale, digits)


def table1_rows(scenarios, results) -> list[dict]:
    """Table I re-created: our Rbar_s^exp (realism off / on) beside the paper's, plus R_s, t_r - t_a, min I."""
    rows = []
    for suf, layer in (("", "off"), ("_real", "on")):
        for base, label, ro in TABLE1_ROWS:
            name = base + suf
            s = results[name]["summary"]
            W = scenarios[name].params.window
            st = mc_stats(s["modified_restoration"])
            rows.append(dict(
                case=name, description=label, resilient_operation=ro, realism=layer,
                paper_rbar_pct=PAPER_TABLE1[base], rbar_pct_mean=100 * st["mean"],
                rbar_pct_ci_lo=100 * st["ci_lo"], rbar_pct_ci_hi=100 * st["ci_hi"],
                rbar_pct_p2_5=100 * st["p2_5"], rbar_pct_p97_5=100 * st["p97_5"],
                restoration_mean=mc_stats(s["restoration"])["mean"],
                time_to_recover_mean=mc_stats(s["time_to_recover"])["mean"],
                recovered_frac=float(np.mean(s["recovered"])),
                min_index_mean=mc_stats(s["min_index"])["mean"],
                nor_integral_mean=mc_stats(
                    s["mean_index_window"] / np.where(s["modified_restoration"] < 1, 1 - s["modified_restoration"], 1)
                )["mean"] * float(W[1] - W[0]),
                seeds=int(s["min_index"].shape[0]),
                derived_from_twin=results[name].get("derived", ""),
            ))
    return rows


TABLE1_REFERENCE_TEXT = (
    "Paired: each run against its attack-free twin on the same noise (the engine's `modified_restoration`, "
    "table1.md). Unpaired: run s against the attack-free run of seed s + 1 (mod S), an independent noise draw, "
    "as the paper's Rbar_s^exp divides two separate flights (`jaxtvfc.engine.unpaired_rbar`). Mean [95 % "
    "interval of the mean] over the seeds; the 2.5-97.5 % column is the spread of single unpaired flights. "
    "Readings: ideal (realism off); realism on (sample-and-hold, latency, saturation, lag); velocity "
    "disturbance (the `_dist` cases: the ideal cases with the velocity-channel noise `noise.vel` raised until "
    "the attack-free index on the window is the experiment's 0.984 = 24.61 / 25, see sweeps/paper/exp_s1_normal_dist.toml).")

#: The readings of the Table I cases: file suffix -> what the case models.
READINGS = [
    ("", "ideal (realism off)"),
    ("_real", "realism on"),
    ("_dist", "velocity disturbance"),
]


def unpaired_rbar_seeds(summary: dict) -> np.ndarray:
    """Per seed, Rbar_s^exp against the attack-free run of the next seed (:func:`jaxtvfc.engine.unpaired_rbar`):
    the paper's two-flight reading. The twin's mean index on the window is recovered from the paired
    number, I_ref = I / (1 - Rbar) (the twin-derived attack-free case: its own index)."""
    from jaxtvfc.engine import unpaired_rbar

    a = np.asarray(summary["mean_index_window"], float)
    r = np.asarray(summary["modified_restoration"], float)
    return unpaired_rbar(a, a / np.where(r < 1, 1 - r, 1.0))


def table1_reference_rows(scenarios, results) -> list[dict]:
    """Table I under both references, paired (the twin on the same noise) and unpaired (the
    attack-free run of another seed), for every reading of the cases, with the attack-free index."""
    rows = []
    for suf, reading in READINGS:
        for base, label, ro in TABLE1_ROWS:
            s = results[base + suf]["summary"]
            pa, un = mc_stats(s["modified_restoration"]), mc_stats(unpaired_rbar_seeds(s))
            a = np.asarray(s["mean_index_window"], float)
            ref = mc_stats(a / np.where(s["modified_restoration"] < 1, 1 - s["modified_restoration"], 1.0))
            rows.append(dict(case=base + suf, description=label, resilient_operation=ro, reading=reading,
                             paper_rbar_pct=PAPER_TABLE1[base],
                             paired_pct_mean=100 * pa["mean"], paired_pct_ci_lo=100 * pa["ci_lo"],
                             paired_pct_ci_hi=100 * pa["ci_hi"], paired_pct_p2_5=100 * pa["p2_5"],
                             paired_pct_p97_5=100 * pa["p97_5"],
                             unpaired_pct_mean=100 * un["mean"], unpaired_pct_ci_lo=100 * un["ci_lo"],
                             unpaired_pct_ci_hi=100 * un["ci_hi"], unpaired_pct_p2_5=100 * un["p2_5"],
                             unpaired_pct_p97_5=100 * un["p97_5"],
                             attack_free_index_mean=ref["mean"], seeds=pa["n"]))
    return rows


def table1_reference_markdown(scenarios, results) -> str:
    """:func:`table1_reference_rows` as Markdown: one line per case and reading."""
    body = []
    for r in table1_reference_rows(scenarios, results):
        ci = "[{:.3g}, {:.3g}]"
        body.append([r["description"], r["resilient_operation"], r["reading"], f"{r['paper_rbar_pct']:.2f} %",
                     f"{r['paired_pct_mean']:.3g} " + ci.format(r["paired_pct_ci_lo"], r["paired_pct_ci_hi"]) + " %",
                     f"{r['unpaired_pct_mean']:.3g} " + ci.format(r["unpaired_pct_ci_lo"], r["unpaired_pct_ci_hi"]) + " %",
                     ci.format(r["unpaired_pct_p2_5"], r["unpaired_pct_p97_5"]) + " %",
                     f"{r['attack_free_index_mean']:.4f}"])
    header = ["Case (Scenario 1)", "RO", "reading", "paper", "paired Rbar_s^exp", "unpaired Rbar_s^exp",
              "unpaired: 2.5-97.5 % over seeds", "attack-free mean I on [15, 40] s"]
    return _md_table(header, body)


def _md_table(header, rows) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(x).replace("|", "\\|") for x in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def table1_markdown(scenarios, results) -> str:
    """Table I as Markdown (ours: mean [95 % CI of the mean] over seeds)."""
    body = []
    for base, label, ro in TABLE1_ROWS:
        r = [label, ro, f"{PAPER_TABLE1[base]:.2f} %"]
        for suf in ("", "_real"):
            r.append(_stat(results, base + suf, "modified_restoration", 100, 3) + " %")
        r += [_stat(results, base, "restoration"), _stat(results, base, "time_to_recover"),
              _stat(results, base, "min_index", digits=4),
              _stat(results, base + "_real", "restoration"), _stat(results, base + "_real", "time_to_recover"),
              _stat(results, base + "_real", "min_index", digits=4)]
        body.append(r)
    header = ["Case (Scenario 1)", "RO", "paper Rbar_s^exp", "ours, realism off", "ours, realism on",
              "R_s off", "t_r - t_a off [s]", "min I off", "R_s on", "t_r - t_a on [s]", "min I on"]
    return _md_table(header, body)


def write_tables(out, scenarios, results, rows) -> None:
    """metrics_mc.{csv,md}, table1.{csv,md}."""
    import pandas as pd

    with _io.atomic_path(out / "metrics_mc.csv") as tmp:
        pd.DataFrame(rows).to_csv(tmp, index=False, float_format="%.6g")
    with _io.atomic_path(out / "table1.csv") as tmp:
        pd.DataFrame(table1_rows(scenarios, results)).to_csv(tmp, index=False, float_format="%.6g")
    with _io.atomic_path(out / "table1_reference.csv") as tmp:
        pd.DataFrame(table1_reference_rows(scenarios, results)).to_csv(tmp, index=False, float_format="%.6g")
    _io.atomic_write_text(out / "table1_reference.md",
        "# Table I, paired and unpaired reference (Scenario 1, Rbar_s^exp over [15, 40] s)\n\n"
        + TABLE1_REFERENCE_TEXT + "\n\n" + table1_reference_markdown(scenarios, results))
    _io.atomic_write_text(out / "table1.md",
        "# Table I re-created (Scenario 1, Rbar_s^exp over [15, 40] s)\n\n"
        "Ours: mean [95 % interval of the mean] over the noise seeds; R_s, t_r - t_a and min I use the\n"
        "attack-free twin as reference (recovered when I >= I_ref - 1e-3). RO = resilient operation\n"
        "(CL-based gain tuning, mode cl_gain).\n\n" + table1_markdown(scenarios, results))
    body = []
    for c in CASES:
        s = results[c.name]["summary"]
        n = s["min_index"].shape[0]
        body.append([c.name, c.figure, n, _stat(results, c.name, "modified_restoration", 100) + " %",
                     _stat(results, c.name, "restoration"), _stat(results, c.name, "time_to_recover"),
                     f"{np.mean(s['recovered']):.2f}", _stat(results, c.name, "min_index", digits=4),
                     _stat(results, c.name, "mean_index_window", digits=4),
                     f"{np.mean(s['diverged']):.2f}",
                     "-" if c.twin_of else _stat(results, c.name, "false_alarm_rate", digits=2)])
    header = ["case", "figure", "seeds", "Rbar_s^exp", "R_s", "t_r - t_a [s]", "recovered", "min I",
              "mean I on window", "diverged", "false-alarm rate"]
    _io.atomic_write_text(out / "metrics_mc.md",
        "# Every case: Monte Carlo summary (mean [95 % CI of the mean])\n\n"
        "Full statistics of every metric (mean, CI, 2.5/97.5 % spread over seeds, per-agent detection\n"
        "delays) are in `metrics_mc.csv`. Attack-free cases marked by `-` are read from the attack-free\n"
        "twin of an attacked case (same noise).\n\n" + _md_table(header, body))


# ----------------------------------------------------------------------------------------------
# Claims
# ----------------------------------------------------------------------------------------------


def growth_fit(scenarios, results) -> dict:
    """Fitted d log|xi_4|/dt after the unstable onset (mode none) vs sigma (kappa_g c_a - 1)."""
    name = "sim_res_unstable_none"
    p = scenarios[name].params
    i = 3
    pred = float(p.sigma[i, 0, 0]) * (float(p.kappa_g[i]) * float(p.attack_ca[i]) - 1.0)
    tr = results[name]["traj"]
    slopes, counts = xi_growth_rate(tr, i, float(p.attack_t_start[i]))
    ok = np.isfinite(slopes)
    xi = np.linalg.norm(tr["xi"][0, :, i, :], axis=-1)
    t = tr["time"][0]
    cross = np.nonzero((t > float(p.attack_t_start[i])) & (xi >= 1.0))[0]
    t_ref = float(t[cross[0]]) if cross.size else float(p.attack_t_start[i]) + 2.0
    st = mc_stats(slopes[ok])
    return dict(predicted=pred, slopes=slopes, mean=st["mean"], stats=st, n=int(ok.sum()),
                points=counts, t_ref=t_ref, xi_ref=1.0, rel_err=abs(st["mean"] - pred) / pred)


def _tr(results, name):
    return results[name]["traj"]


def _mean_over(tr, key, t0, t1, agent=None):
    t = tr["time"][0]
    m = window_mask(t, t0, t1)
    y = tr[key][:, m] if agent is None else tr[key][:, m, agent]
    return y


@dataclasses.dataclass(frozen=True)
class Evidence:
    """What a claim's measure reads: the scenarios and results of this run, and the growth fit."""

    scenarios: dict
    results: dict
    fit: dict

    @property
    def dur(self) -> float:
        """Duration of the simulation cases (Figs. 3-4, 9-12)."""
        return self.scenarios["sim_fig3a_no_attack"].config.duration

    def traj(self, case: str) -> dict:
        return self.results[case]["traj"]

    def summary(self, case: str) -> dict:
        return self.results[case]["summary"]

    def over(self, case: str, key: str, t0: float, t1: float, agent=None):
        """Recorded ``key`` of ``case`` on ``t0 <= t < t1``, ``(S, T')`` (or one agent's)."""
        return _mean_over(self.traj(case), key, t0, t1, agent)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One result claim of the paper, checked against this run.

    Attributes:
        id: ``C1`` ... (the report's order is the registry's).
        figure: where the paper makes it.
        statement: the paper's statement.
        measure: :class:`Evidence` -> our numbers, by name.
        ours: the report's "ours" column, a ``str.format`` template over the numbers.
        verdict: the numbers -> ``"supported"``, ``"partly"`` or ``"contradicted"`` (:func:`rule`,
            :func:`fixed`).
        note: why we disagree (shown for verdicts other than supported), a template like ``ours``.
    """

    id: str
    figure: str
    statement: str
    measure: Callable[[Evidence], dict]
    ours: str
    verdict: Callable[[dict], str]
    note: str = ""

    def check(self, ev: Evidence) -> dict:
        """``{id, figure, claim, ours, verdict, note}`` of this run."""
        v = self.measure(ev)
        return dict(id=self.id, figure=self.figure, claim=self.statement, ours=self.ours.format(**v),
                    verdict=self.verdict(v), note=self.note.format(**v))


CLAIMS: list[Claim] = []
"""The registry: every result claim of the paper, in report order (:func:`claim` adds one)."""


def rule(test: Callable[[dict], bool], yes: str = "supported", no: str = "partly") -> Callable[[dict], str]:
    """Verdict ``yes`` where ``test(numbers)`` holds, else ``no``."""
    return lambda v: yes if test(v) else no


def fixed(verdict: str) -> Callable[[dict], str]:
    """The same verdict whatever the numbers (a claim the model cannot reproduce, or only in part)."""
    return lambda v: verdict


def claim(cid: str, figure: str, statement: str, *, ours: str, verdict: Callable[[dict], str], note: str = ""):
    """Register the decorated ``measure`` as claim ``cid`` of :data:`CLAIMS`."""
    def register(measure: Callable[[Evidence], dict]):
        assert cid not in {c.id for c in CLAIMS}, cid
        CLAIMS.append(Claim(cid, figure, statement, measure, ours, verdict, note))
        return measure
    return register


def claims(scenarios, results, fit=None) -> list[dict]:
    """Every claim of :data:`CLAIMS` with the number that supports or contradicts it."""
    ev = Evidence(scenarios, results, fit or growth_fit(scenarios, results))
    return [c.check(ev) for c in CLAIMS]


_OTHERS = [a for a in range(6) if a not in (0, 3)]  # the unattacked agents of Figs. 9-12


@claim("C1", "Fig. 3a", "Without attack the index converges to one (Sec. III-D).",
       ours="min I over [2, {dur:.0f}] s = {min_index:.5f}; mean gap 1 - I = {gap:.2e} (the O(dt) hold bias, NOTES 11)",
       verdict=rule(lambda v: v["min_index"] > 0.99, no="contradicted"))
def _c1(ev: Evidence) -> dict:
    y = ev.over("sim_fig3a_no_attack", "index", 2.0, ev.dur)
    return dict(dur=ev.dur, min_index=y.min(), gap=np.mean(1 - y))


@claim("C2", "Fig. 3b", "Under the hybrid attack on agent 1 the index decreases far from one after t_a1 = 15 s; agent 1's neighbours also leave the formation.",
       ours="min I after 15 s = {min_index:.3f}; mean I over [15, {dur:.0f}] s = {mean_index:.3f}",
       verdict=rule(lambda v: v["min_index"] < 0.8))
def _c2(ev: Evidence) -> dict:
    y = ev.over("sim_fig3b_hybrid1", "index", 15.0, ev.dur)
    return dict(dur=ev.dur, min_index=y.min(), mean_index=y.mean())


@claim("C3", "Fig. 4 left", "A constant additive bias lowers the index to a level without time dependence; under the hybrid attack the index varies with the formation and trajectory.",
       ours="std of I over [{lo:.0f}, {hi:.0f}] s (formation held): additive {std_add:.2e} (level {level_add:.3f}), "
            "hybrid {std_hyb:.2e} (range {min_hyb:.3f}-{max_hyb:.3f})",
       verdict=rule(lambda v: v["std_hyb"] > 5 * v["std_add"]))
def _c3(ev: Evidence) -> dict:
    lo, hi = min(47.0, ev.dur - 8.0), ev.dur
    ya = ev.over("sim_fig4l_additive1", "index", lo, hi)
    yh = ev.over("sim_fig3b_hybrid1", "index", lo, hi)
    return dict(lo=lo, hi=hi, std_add=ya.std(), level_add=ya.mean(), std_hyb=yh.std(), min_hyb=yh.min(),
                max_hyb=yh.max())


@claim("C4", "Fig. 4 right", "Attacks on several agents (1 and 4) degrade the index more than one attack.",
       ours="mean I over [25, {dur:.0f}] s: agent 1 additive only {one:.3f}; + agent 4 hybrid {two:.3f}",
       verdict=rule(lambda v: v["two"] < v["one"], no="contradicted"))
def _c4(ev: Evidence) -> dict:
    return dict(dur=ev.dur, one=ev.over("sim_fig4l_additive1", "index", 25.0, ev.dur).mean(),
                two=ev.over("sim_fig4r_add1_hybrid4", "index", 25.0, ev.dur).mean())


@claim("C5", "Fig. 4 right, Sec. III-D", "The unstable attack makes the index oscillate (constant switching between local and global tracking).",
       ours="no oscillation: |xi_4| grows exponentially at {rate:.4g} /s (fit over {n} seeds; "
            "theory sigma (kappa_g c_a - 1) = {predicted:.4g} /s, rel. error {rel_err_pct:.2f} %); "
            "the deterministic Fig. 4 run diverges (|x~| > 1e6 m) at t = {t_diverged:.2f} s; "
            "mode none Figs. 9-12 runs diverge in {diverged_pct:.0f} % of seeds",
       verdict=fixed("contradicted"),
       note="The paper's own Lyapunov derivative V' = (kappa_g c_a - 1) xi^T xi > 0 gives exponential growth, not oscillation (NOTES 1). "
            "The fitted rate at dt = 0.01 s sits a few per cent below sigma (kappa_g c_a - 1) because the command is held over the step "
            "(an O(dt) effect: sigma (kappa_g c_a - 1) dt = 0.09); tests/test_paper.py repeats the fit at dt = 2 ms and finds it within 2 %.")
def _c5(ev: Evidence) -> dict:
    fit = ev.fit
    return dict(rate=fit["mean"], n=fit["n"], predicted=fit["predicted"], rel_err_pct=100 * fit["rel_err"],
                t_diverged=float(ev.summary("sim_fig4r_add1_unstable4")["diverged_time"][0]),
                diverged_pct=100 * np.mean(ev.summary("sim_res_unstable_none")["diverged"]))


@claim("C6", "Fig. 9", "The CL recovery approach keeps the index at a constantly high level during the attacks.",
       ours="min I over [15, 40] s (mean over seeds of the per-seed minimum): cl {cl:.4f} vs none {none:.4f}",
       verdict=rule(lambda v: v["cl"] > 0.95))
def _c6(ev: Evidence) -> dict:
    return dict(cl=ev.over("sim_res_unstable_cl", "index", 15.0, 40.0).min(axis=1).mean(),
                none=ev.over("sim_res_unstable_none", "index", 15.0, 40.0).min(axis=1).mean())


@claim("C7", "Fig. 9", "With CL recovery the index never closely approaches one, even without attacks, because the estimate is less accurate than external positioning.",
       ours="mean I over [2, 15) s (no attack yet): cl {cl:.5f}, none {none:.5f}",
       verdict=rule(lambda v: v["cl"] > 0.99, yes="not reproduced under our reading", no="supported"),
       note="Our reading accepts the GPS whenever it is healthy, so the estimate is the GPS-fused EIF estimate (error ~ 5e-4 m) "
            "and the index is ~1; the paper's lower level is not reproduced. The reading never tested the paper's explanation "
            "(an estimate less accurate than external positioning, e.g. CL without GPS), so this is not a contradiction.")
def _c7(ev: Evidence) -> dict:
    return dict(cl=ev.over("sim_res_unstable_cl", "index", 2.0, 15.0).mean(),
                none=ev.over("sim_res_unstable_none", "index", 2.0, 15.0).mean())


@claim("C8", "Fig. 10", "D_KL of agents 1 and 4 jumps drastically above the threshold when they are attacked.",
       ours="median D_KL: agent 1 in [15, 30) s {kl1:.3g}, agent 4 in [26, 40) s {kl4:.3g}; "
            "unattacked agents' max {kl_others:.3g} (chi = {chi:g}); detection delay agent 1 {delay1:.3g} s, agent 4 {delay4:.3g} s",
       verdict=rule(lambda v: v["kl1"] > v["chi"] and v["kl_others"] < v["chi"]),
       note="Unattacked agents cross chi only rarely (false-alarm rate {false_alarm_rate:.1e} in mode cl), from noise and the "
            "transients the attacks cause in their neighbours. The unstable attack starts at xi ~ 0 (Assumption 5) and is flagged as soon "
            "as c_a xi exceeds the noise-level innovation (NOTES 2).")
def _c8(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl"
    ko = np.concatenate([ev.over(case, "kl", 0.0, ev.dur, a) for a in _OTHERS])
    dd = ev.summary(case)
    d1 = np.where(dd["detected"][:, 0], dd["detection_delay"][:, 0], np.nan)
    d4 = np.where(dd["detected"][:, 3], dd["detection_delay"][:, 3], np.nan)
    return dict(kl1=np.median(ev.over(case, "kl", 15.0, 30.0, 0)), kl4=np.median(ev.over(case, "kl", 26.0, 40.0, 3)),
                kl_others=ko.max(), chi=float(ev.scenarios[case].params.chi), delay1=np.nanmean(d1),
                delay4=np.nanmean(d4), false_alarm_rate=np.mean(dd["false_alarm_rate"]))


@claim("C9", "Fig. 11", "The GPS quality beta decreases when an agent is under attack.",
       ours="mean beta: agent 1 in [15, 30) s {beta1:.3f}, agent 4 in [27, 40) s {beta4:.3f}; unattacked agents' mean {beta_others:.3f}",
       verdict=rule(lambda v: v["beta1"] < 0.2 and v["beta_others"] > 0.8))
def _c9(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    bo = np.concatenate([ev.over(case, "beta", 0.0, ev.dur, a) for a in _OTHERS])
    return dict(beta1=ev.over(case, "beta", 15.0, 30.0, 0).mean(), beta4=ev.over(case, "beta", 27.0, 40.0, 3).mean(),
                beta_others=bo.mean())


@claim("C10", "Fig. 12", "kappa_g of the attacked agents decreases to zero while the normal agents keep their own value.",
       ours="max kappa_g1 over [20, 30) s {kappa1:.3g}; max kappa_g4 over [32, 40) s {kappa4:.3g}; "
            "min kappa_g of unattacked agents {kappa_others:.4g} = {kappa_others_pct:.1f} % of the bound {kappa_max:g}",
       verdict=rule(lambda v: v["kappa1"] < 0.05 and v["kappa_others"] >= 0.9 * v["kappa_max"]))
def _c10(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    kmax = float(ev.scenarios[case].params.kappa_g_max)
    go = np.stack([ev.over(case, "kappa_g", 0.0, ev.dur, a).min(axis=1) for a in _OTHERS]).min(axis=0)
    return dict(kappa1=ev.over(case, "kappa_g", 20.0, 30.0, 0).max(axis=1).max(),
                kappa4=ev.over(case, "kappa_g", 32.0, 40.0, 3).max(axis=1).max(),
                kappa_others=go.min(), kappa_others_pct=100 * go.min() / kmax, kappa_max=kmax)


@claim("C11", "Fig. 12", "After the attacks are removed (30 s and 40 s), kappa_g1 and kappa_g4 recover to their original value.",
       ours="time back to 90 % of the bound after the attack ends: agent 1 {mean1:.3g} s (max {max1:.3g}), agent 4 {mean4:.3g} s (max {max4:.3g})",
       verdict=rule(lambda v: v["all_recovered"]))
def _c11(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    p = ev.scenarios[case].params
    kmax = float(p.kappa_g_max)
    r1 = kappa_recovery(ev.traj(case), 0, float(p.attack_t_end[0]), kmax)
    r4 = kappa_recovery(ev.traj(case), 3, float(p.attack_t_end[3]), kmax)
    return dict(mean1=np.mean(r1), max1=np.max(r1), mean4=np.mean(r4), max4=np.max(r4),
                all_recovered=bool(np.all(np.isfinite(r1)) and np.all(np.isfinite(r4))))


@claim("C12", "Sec. IV-C, Fig. 9", "With a very small kappa_g the network stays stable even under the unstable attack (resilient operation).",
       ours="diverged runs: none {none_pct:.0f} %, cl {cl_pct:.0f} %, cl_gain {cl_gain_pct:.0f} %; max |xi_4| in cl_gain {xi_max:.3g}",
       verdict=rule(lambda v: v["cl_gain"] == 0 and v["cl"] == 0),
       note="In cl/cl_gain the diverging GPS is rejected once D_KL > chi, so the loop no longer sees c_a xi.")
def _c12(ev: Evidence) -> dict:
    frac = {m: np.mean(ev.summary(f"sim_res_unstable_{m}")["diverged"]) for m in ("none", "cl", "cl_gain")}
    xi_max = np.linalg.norm(ev.traj("sim_res_unstable_cl_gain")["xi"][:, :, 3, :], axis=-1).max()
    return dict(**frac, **{f"{m}_pct": 100 * f for m, f in frac.items()}, xi_max=xi_max)


def _table1_rbar(ev: Evidence) -> dict:
    """Mean Rbar_s^exp in percent of every Table I case (every reading), keyed by case name."""
    return {k: 100 * mc_stats(ev.summary(k)["modified_restoration"])["mean"]
            for k in [b + s for b, _, _ in TABLE1_ROWS for s, _ in READINGS]}


@claim("C13", "Table I", "Resilient operation lowers Rbar_s^exp (23.78 % without, 8.48 % with, Scenario 1).",
       ours="ours (realism off / on): without RO {exp_s1_additive_none:.3g} % / {exp_s1_additive_none_real:.3g} %; "
            "with RO {exp_s1_additive_clgain:.3g} % / {exp_s1_additive_clgain_real:.3g} %",
       verdict=rule(lambda v: v["exp_s1_additive_clgain"] < v["exp_s1_additive_none"] / 2),
       note="Direction reproduced; magnitudes differ (see the Table I discussion).")
def _c13(ev: Evidence) -> dict:
    return _table1_rbar(ev)


@claim("C14", "Table I", "Adding the unstable attack on agent 4 changes Rbar_s^exp with RO only slightly (8.99 % vs 8.48 %).",
       ours="ours: {exp_s1_add_unstable_clgain:.3g} % vs {exp_s1_additive_clgain:.3g} % (off); "
            "{exp_s1_add_unstable_clgain_real:.3g} % vs {exp_s1_additive_clgain_real:.3g} % (on); criterion: "
            "'slightly' = the two RO rows (realism off) differ by less than max(2 percentage points, half the additive RO row)",
       verdict=rule(lambda v: abs(v["exp_s1_add_unstable_clgain"] - v["exp_s1_additive_clgain"])
                    < max(2.0, 0.5 * v["exp_s1_additive_clgain"])))
def _c14(ev: Evidence) -> dict:
    return _table1_rbar(ev)


@claim("C15", "Sec. V-A, Table I caption", "Without attack the index stays around 0.985 (int_15^40 Nor = 24.61).",
       ours="mean Nor over [15, 40] s: {off:.4f} (realism off), {on:.4f} (on), {dist:.4f} (velocity disturbance); "
            "integral {off_int:.3f} / {on_int:.3f} / {dist_int:.3f}",
       verdict=fixed("partly"),
       note="The ideal double integrator tracks almost exactly; the quadrotors' 1.5 % loss is not modelled except through the "
            "realism layer, and by the `_dist` cases, whose velocity-channel disturbance was fitted to this level (so their "
            "agreement is by construction, not a prediction).")
def _c15(ev: Evidence) -> dict:
    nor = {}
    for suf, key in (("", "off"), ("_real", "on"), ("_dist", "dist")):
        sc = ev.scenarios["exp_s1_normal" + suf]
        W = sc.params.window
        w_len, w_eff = float(W[1] - W[0]), min(float(W[1]), sc.config.duration) - float(W[0])
        nor[key + "_int"] = float(np.mean(ev.summary("exp_s1_normal" + suf)["mean_index_window"])) * w_len
        nor[key] = nor[key + "_int"] / w_eff
    return nor


@claim("C16", "Sec. V-A, Fig. 13", "With the additional unstable attack and RO the index stays above 0.85 and keeps increasing.",
       ours="min I after 20 s {min_index:.3f}; slope of mean I over the second half of [20, end] {slope:.2e} /s",
       verdict=rule(lambda v: v["min_index"] > 0.85 and v["slope"] > 0))
def _c16(ev: Evidence) -> dict:
    case = "exp_s1_add_unstable_clgain"
    end = ev.scenarios[case].config.duration
    tr = ev.traj(case)
    y = ev.over(case, "index", 20.0, end)
    t = tr["time"][0][window_mask(tr["time"][0], 20.0, end)]
    half = t >= t[0] + 0.5 * (t[-1] - t[0])
    return dict(min_index=y.min(), slope=np.polyfit(t[half], y.mean(axis=0)[half], 1)[0])


@claim("C17", "Sec. V-B, Fig. 15", "Scenario 2: the attack-free index varies around 0.9; under the additive + unstable attacks with RO it degrades only slightly.",
       ours="attack-free mean I over the window {nor:.4f}; Rbar_s^exp with RO {rbar} %",
       verdict=fixed("partly"),
       note="The index level differs (ideal tracking), the small degradation is reproduced.")
def _c17(ev: Evidence) -> dict:
    sc2 = ev.scenarios["exp_s2_normal"]
    W2 = sc2.params.window
    nor = float(np.mean(ev.summary("exp_s2_normal")["mean_index_window"])) * float(W2[1] - W2[0]) / (
        min(float(W2[1]), sc2.config.duration) - float(W2[0]))
    return dict(nor=nor, rbar=fmt_ci(mc_stats(ev.summary("exp_s2_add_unstable_clgain")["modified_restoration"]), 100))


@claim("C18", "Fig. 16", "Scenario 2: the attacked agents' kappa_g decrease (0 <= kappa_g <= 0.4).",
       ours="max kappa_g1 after 20 s {kappa1:.3g} (bound {kappa_max:g})",
       verdict=rule(lambda v: v["kappa1"] < 0.1 * v["kappa_max"]))
def _c18(ev: Evidence) -> dict:
    case = "exp_s2_add_unstable_clgain"
    return dict(kappa1=ev.over(case, "kappa_g", 20.0, ev.scenarios[case].config.duration, 0).max(axis=1).max(),
                kappa_max=float(ev.scenarios[case].params.kappa_g_max))


@claim("C19", "Sec. III-C", "If the system becomes unstable, the index goes to zero.",
       ours="last index before the divergence bound: {last:.3g} (afterwards the run is frozen and scored 0)",
       verdict=rule(lambda v: v["last"] < 0.1),
       note="NOTES 3: the local errors of the neighbours grow with the diverging agent, so the ratio need not reach 0 before the bound.")
def _c19(ev: Evidence) -> dict:
    tr = ev.traj("sim_fig4r_add1_unstable4")
    return dict(last=tr["index"][0][~tr["diverged"][0]][-1])


# ----------------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------------

OPEN_CHOICES = [
    ("Formation schedule (NOTES 4)", "Simulation: hexagon held to 12 s, quintic C2 change to the rectangle reached at 15 s, rectangle 15-30 s, change 30-45 s to the triangle. Experiments: start in the hexagon; S1 changes 10-20 s and 20-30 s, S2 5-20 s and 20-35 s."),
    ("Formation size", "Circumradius 1 m (simulation), 0.5 m (experiments); rectangle 2 size x size; agents numbered counter-clockwise from +x."),
    ("Sensing topology (NOTES 5)", "Ring 1-2-...-6-1 plus chords 2-6 and 3-5 (connected, degrees 2-3, agents 1 and 4 not adjacent)."),
    ("Simulation Q, R and noise (NOTES 6)", "The experiments' Q = 0.02^2 I, R_gps = R_rel = (5e-4)^2 I with matching sensor noise; Figs. 3-4 (mode none, estimator not in the loop) are run noise-free."),
    ("Velocity in the prediction (NOTES 8)", "velocity_blend = 0.5: mean of xdot(k-1) (alg:1) and xdot(k) (eq:state_estimate), exact under the zero-order hold."),
    ("Dimension of the EIF (NOTES 9)", "n-dimensional (2-D simulation, 3-D experiments), isotropic covariances."),
    ("Gain tuning (NOTES 10)", "Projection 0 <= kappa_g <= nominal kappa_g (2 in the simulation, 0.8 in S1, 0.4 in S2 = the caption's bound); tuning from 10 s in every case (not given for the experiments); the attacker's xi uses the nominal kappa_g; explicit Euler at the command period."),
    ("Agent 4's attack in Figs. 9-12 (NOTES 7)", "Both shipped: unstable (text) and U-hybrid delta = 2, Delta = [-2, -2], c_a = 5 (caption)."),
    ("'Additive' with delta_x1 = 2 in the captions", "Additive means delta = 1 (Sec. III-B), so agent 1's additive attack is x + [-2, -2]."),
    ("Unstable onset (NOTES 2)", "Attacks start at xi ~ 0; noise (or, noise-free, the O(dt) residue) sets the growth off. Rates, not trajectories, are compared."),
    ("Restoration tolerance (NOTES 11)", "Recovered when I >= I_ref - 1e-3 against the attack-free twin with the same noise; R_s integrates 1 - I from t_a to the last unrecovered step (to the end when never recovered)."),
    ("Rbar_s^exp reference", "Nor = attack-free twin of the same case (same noise, same mode), window [15, 40] s; duration of the experiments 40 s. The paper divides two separate flights: table1_reference.md also gives the unpaired reading (the twin of the next seed)."),
    ("Attack-free level (Table I caption: 0.985)", "The `_dist` cases raise the velocity-channel noise (noise.vel, the filter's Q unchanged) until the attack-free index on the window is 24.61 / 25, fitted by `jaxtvfc calibrate` (results/calibration/disturbance)."),
    ("Divergence (NOTES 16)", "A run whose tracking error exceeds 1e6 m is frozen and scored I = 0 from then on (flagged diverged)."),
    ("Scenario 2 attack and index weights", "Not given: S1's Delta = [-1.5, -2.5, -1.0] m at 15 s, unstable c_a = 5 at 20 s, vartheta = 20, alpha = 3."),
    ("Scenario 1 trajectory", "Stationary h^d = [0, 0, 0.9] m written as a zero-amplitude lemniscate so that Scenarios 1 and 2 share a compiled kernel (identical h, hdot = hddot = 0)."),
    ("Time step and integrator", "dt = 0.01 s, exact ZOH of the double integrator; realism runs use a 1/600 s base step."),
    ("Monte Carlo", "Noisy cases over the seeds 0..S-1 (the same keys in every case: paired comparisons); mean, 95 % Student-t interval of the mean and the 2.5-97.5 % spread."),
]

REALISM = [
    ("sense_every = 5 at dt = 1/600 s", "MOCAP sample-and-hold at 120 Hz", "paper, Sec. V"),
    ("command_every = 6", "commands (estimator, tuning, controller) at 100 Hz, held", "paper, Sec. V"),
    ("latency_steps = 12 (20 ms)", "one 120-Hz frame + processing + one 100-Hz radio slot", "assumed; order of the crazyswarm end-to-end latency (Preiss et al., ICRA 2017)"),
    ("u_max = 3.5 m/s^2", "g tan(20 deg): the firmware's roll/pitch limit", "bitcraze/crazyflie-firmware position_controller_pid.c (rLimit = pLimit = 20 deg)"),
    ("actuator_tau = 0.1 s", "first-order lag standing in for the on-board inner loop", "assumed order of magnitude (cf. Foerster 2015, Crazyflie 2.0 system identification, ETH)"),
]


#: The committed calibration study whose numbers the "why not closer" paragraph quotes (a checkout only).
CALIBRATION_JSON = _resources.sweeps_dir().parent / "results" / "calibration" / "calibration.json"


def _mean_pct(results, case: str) -> float:
    return 100 * float(np.mean(results[case]["summary"]["modified_restoration"]))


def why_not_closer(results, calibration: Optional[Path] = None) -> str:
    """The Table I discussion, every number measured: this run's readings (ideal, realism, velocity
    disturbance; paired and unpaired) and the calibration study's reach (``results/calibration``)."""
    import json

    base = ("exp_s1_additive_none", "exp_s1_additive_clgain", "exp_s1_add_unstable_clgain")
    unp = {c + suf: 100 * float(np.mean(unpaired_rbar_seeds(results[c + suf]["summary"])))
           for c in base for suf, _ in READINGS}
    nor_dist = float(np.mean(results["exp_s1_normal_dist"]["summary"]["mean_index_window"]))
    parts = [
        "Our no-resilience row is {:.3g} % (paper 23.78 %), the resilient rows {:.3g} % and {:.3g} % (paper 8.48 % "
        "and 8.99 %), realism off, paired. The reference does not explain the gap: unpaired (the attack-free run of "
        "another seed, as the paper's two flights) the rows are {:.3g} %, {:.3g} % and {:.3g} %. Neither does the "
        "attack-free level: the velocity disturbance that brings the attack-free index to {:.4f} (the experiment's "
        "0.984) moves the no-resilience row to {:.3g} % paired / {:.3g} % unpaired, away from the paper (the attacked "
        "flight's index falls with the reference's), and the resilient rows to {:.3g} % / {:.3g} %; the realism layer "
        "moves every row by at most {:.2g} percentage points.".format(
            _mean_pct(results, base[0]), _mean_pct(results, base[1]), _mean_pct(results, base[2]),
            unp[base[0]], unp[base[1]], unp[base[2]], nor_dist,
            _mean_pct(results, base[0] + "_dist"), unp[base[0] + "_dist"],
            _mean_pct(results, base[1] + "_dist"), _mean_pct(results, base[2] + "_dist"), _realism_shift(results))]
    path = CALIBRATION_JSON if calibration is None else calibration
    if not path.is_file():
        parts.append("The calibration study's numbers: `jaxtvfc calibrate sweeps/studies/calibrate_table1.toml`.")
        return " ".join(parts)
    cal = json.loads(path.read_text())
    if not all("design" in cal[m] and "mechanisms" in cal[m] for m in cal):  # a study of the earlier format
        parts.append("The calibration study's numbers: `jaxtvfc calibrate sweeps/studies/calibrate_table1.toml`.")
        return " ".join(parts)
    none_hi = max(max(v[0] for v in cal[m]["design"]["values"]) for m in cal)
    mech: dict = {}
    for m in cal:
        for q in cal[m]["mechanisms"]:
            labs = [k for k in q["rows"] if k.endswith(":rbar_exp")][1:]  # the resilient rows
            lo, hi = min(q["rows"][k]["min"] for k in labs), max(q["rows"][k]["max"] for k in labs)
            reached = any(q["rows"][k]["reached"] for k in labs)
            old = mech.get(q["name"], (np.inf, -np.inf, False))
            mech[q["name"]] = (min(old[0], lo), max(old[1], hi), old[2] or reached)
    gam, fits = [], []
    for m in cal:
        sl = cal[m]["tolerance"].get("slice")
        if not sl:
            continue
        labs = list(sl["within"])[1:]
        ok = np.all([sl["within"][k] for k in labs], axis=0)
        vals = [v for v, w in zip(sl["values"], ok) if w]
        ck = cal[m]["check"]["values"]
        cal_rows = " / ".join(f"{100 * ck[k]['calibrated_held_out']:.3g}" for k in ck)
        span = max(float(np.ptp(sl["fitted"][k])) for k in labs)
        se = max(float(np.max(sl["se"][k])) for k in labs)
        if vals:
            fits.append(f"`{m}`")
            gam.append(f"`{m}`: calibrated rows {cal_rows} % on held-out seeds, both resilient rows within 10 % for "
                       f"gamma in [{min(vals):.3g}, {max(vals):.3g}] /s along the slice")
        else:
            gam.append(f"`{m}`: calibrated rows {cal_rows} % on held-out seeds"
                       + (", at a point where the resilient rows do not depend on gamma (the tuning does not act)"
                          if span < 2 * se else "") + ", no gamma on the slice keeps both within 10 %")
    parts.append(
        "The calibration study (results/calibration/REPORT.md: a Sobol design of every unstated number, 16 seeds per "
        "point, bounded least squares, held-out seeds) gives the numbers behind this: no point of its design moves the "
        "no-resilience row above {:.3g} %. Alone (8-point sub-designs, the other numbers at their defaults) the "
        "mechanisms move the resilient rows over {}. Jointly: {}. That a tuning rate far below the stated 1 /s fits "
        "both resilient rows (reading {}) is a hypothesis about the experiment, not a finding.".format(
            100 * none_hi,
            ", ".join(f"{100 * lo:.2g}-{100 * hi:.3g} % ({n}; {'within' if r else 'never within'} 10 % of the paper)"
                      for n, (lo, hi, r) in mech.items()),
            "; ".join(gam), ", ".join(fits) or "none"))
    return " ".join(parts)


def _realism_shift(results) -> float:
    """Largest |Rbar_s^exp(realism on) - Rbar_s^exp(off)| over the Table I rows, in percentage points."""
    d = [abs(np.mean(results[b + "_real"]["summary"]["modified_restoration"])
             - np.mean(results[b]["summary"]["modified_restoration"])) for b, _, _ in TABLE1_ROWS]
    return 100 * max(d)


def write_report(out, scenarios, results, rows, claims_list, figs, info) -> None:
    """REPORT.md: Table I, claim-by-claim verdicts, disagreements, open choices, realism values."""
    seeds = info["seeds"]
    fit = info.get("growth_fit", {})
    t1 = table1_markdown(scenarios, results)
    lines = [
        "# Reproduction report: Resilient TVFC under GPS deception attacks",
        "",
        f"Generated by `jaxtvfc paper{' --quick' if info['quick'] else ''}` ({seeds} noise seeds per noisy case, "
        "float64). Every number below is computed by this run; timings, versions and the git revision are in "
        "[`run_info.json`](run_info.json).",
        "",
        "Figures: " + ", ".join(f"[`{f}`]({f})" for f in figs) + ". Tables: [`table1.md`](table1.md), "
        "[`metrics_mc.md`](metrics_mc.md) (every case and metric; full statistics in `metrics_mc.csv`).",
        "",
        "![Table I cases, Scenario 1](fig13_exp_s1.png)",
        "",
        "## Table I (Scenario 1, Rbar_s^exp over [15, 40] s)",
        "",
        "Ours: mean [95 % interval of the mean] over the seeds. Realism on: " + "; ".join(f"{a} ({b})" for a, b, _ in REALISM) + ".",
        "",
        t1,
        "",
        "**How close, and why not closer.** " + why_not_closer(results),
        "",
        "### Table I, paired and unpaired reference",
        "",
        TABLE1_REFERENCE_TEXT,
        "",
        table1_reference_markdown(scenarios, results),
        "",
        "## Claims of the paper vs this reproduction",
        "",
        _md_table(["id", "figure", "claim (paper)", "ours", "verdict"],
                  [[c["id"], c["figure"], c["claim"], c["ours"], c["verdict"]] for c in claims_list]),
        "",
        "## Disagreements explained",
        "",
    ]
    for c in claims_list:
        if c["verdict"] != "supported" and c["note"]:
            lines.append(f"* **{c['id']} ({c['figure']}), {c['verdict']}.** {c['note']}")
    lines += [
        f"* **Unstable attack.** With kappa_g c_a = {fit.get('kgca', 10):g} > 1 the closed loop obeys "
        f"xi' = sigma (kappa_g c_a - 1) xi: we fit d log|xi_4|/dt = {fit.get('mean', float('nan')):.4g} /s against the "
        f"predicted {fit.get('predicted', float('nan')):.4g} /s. In mode none the run leaves every bound within seconds; in "
        "modes cl/cl_gain the GPS is rejected once D_KL > chi and the loop is contained (C12). The paper's "
        "'oscillation' is not what its own model produces.",
        "* **Detection lock-in.** alg:1 predicts the cooperative-localization update from the neighbours' *desired* "
        "positions (NOTES 14): after a rejection, an agent whose neighbours are displaced keeps an estimate biased "
        "by their tracking errors, and may keep rejecting a healthy GPS. The false-alarm rates in `metrics_mc.md` "
        "show where this happens.",
        "* **Theorem 2** claims a strict decrease; its proof shows V(k|k) <= V(k|k-1) (NOTES 13). Not tested numerically here.",
        "",
        "## Every choice the paper left open",
        "",
    ]
    lines += [f"* **{a}.** {b}" for a, b in OPEN_CHOICES]
    lines += [
        "",
        "## Realism layer (Table I 'realism on')",
        "",
        _md_table(["setting", "meaning", "source"], [list(r) for r in REALISM]),
        "",
        "## Run",
        "",
        _md_table(["group (one compiled kernel)", "mode", "dim", "steps", "batch"],
                  [[", ".join(g["group"]), g["mode"], g["dim"], g["n_steps"], g["batch"]] for g in info["groups"]]),
        "",
        "Wall time per group and in total, the machine and the compilation cache: `run_info.json` (this report "
        "holds no timings, so that a rerun reproduces it byte for byte).",
        "",
    ]
    _io.atomic_write_text(out / "REPORT.md", "\n".join(lines))
