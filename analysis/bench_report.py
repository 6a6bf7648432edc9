"""The report: the targets row by row, the standing checks, and the files of a run.

:func:`targets` are the performance targets the engine is working towards, each with the figure
of the committed run before them (:data:`BEFORE`), the target, the value this run measured and
*met* / *not met*; :func:`checks` the standing criteria kept from earlier work (scaling, NumPy,
compile per group, memory, the scale checks), computed the same way.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

import numpy as np

from jaxtvfc.analysis.bench_compare import pair_medians
from jaxtvfc.analysis.bench_core import HEADLINE_MODE, SECTIONS, Bench, machine_lines

TARGETS = dict(vs_yardstick=0.8, agents_96=0.5, compile_96_s=10.0, swarm_f64=1e7, independent_f64=1.5e7,
               compile_headline_s=5.0)
"""The targets: the headline with the paper's three metrics / the yardstick at equal devices, both
dtypes; the per-agent-step rate at N = 96 / at N = 6 (float64) with the N = 96 compile; the rate
at N = 1,000 and 10,000 agents (float64); independent noise (float64); compile of the headline group."""

BEFORE = dict(vs_yardstick="0.35x / 0.40x (every metric computed)", agents_96="0.15x (compile 8.1 s)",
              swarm="3.4e6 / 2.8e6", independent="9.31e6", compile_headline="6.3 s")
"""The figures of the committed full run these targets were set against (``results/bench/REPORT.md``
at e7cb8ff: the full preset of 2026-12-20, 05:28 UTC, 2-core AMD EPYC), as that report prints them."""

CHECKS = dict(scaling=1.8, vs_numpy_batched=20.0, compile_s=10.0, rss_flat=0.10, swarm_memory=0.25)
"""The standing checks: the headline's 2-device rate / its 1-device rate on one core; headline /
batched NumPy; compile per structure group; peak-RSS growth beyond the result table's as a
fraction of the smaller run's peak; the largest relative gap between the swarm runs' memory
estimate and their measured peak."""


def _rate(row: Optional[dict]) -> Optional[float]:
    return row["agent_steps_per_s"] if row and row.get("agent_steps_per_s") else None


def _ratio(num: Optional[dict], den: Optional[dict]) -> Optional[float]:
    a, c = _rate(num), _rate(den)
    return a / c if a is not None and c is not None else None


def _row(key, name, before, required, values: list, ok, text) -> dict:
    """A target row of one or more measured parts (``ok(values)``: met or not); not measured when
    a part is missing."""
    if not values or any(v is None for v in values):
        return dict(key=key, target=name, before=before, required=required, measured=None, status="not measured")
    return dict(key=key, target=name, before=before, required=required, measured=values if len(values) > 1
                else values[0], text=text(values), status="met" if ok(values) else "not met")


def _sci(v: float) -> str:
    """``1e7``, ``1.5e7``: a rate as the targets are written."""
    m, e = f"{v:.1e}".split("e")
    return f"{m.rstrip('0').rstrip('.')}e{int(e)}"


def _most_devices(b: Bench) -> int:
    return max((r.get("devices", 1) for r in b.rows.get("headline", [])), default=1)


def targets(b: Bench) -> list:
    """The five targets: ``{key, target, before, required, measured, text, status}`` from the rows
    (``measured`` a list where a target has several parts; status ``met``, ``not met`` or
    ``not measured``)."""
    T = TARGETS
    most = _most_devices(b)
    yard = {(r["dtype"], r["devices"]): r for r in b.rows.get("yardstick", []) if r.get("agent_steps_per_s")}
    paired = pair_medians([r for r in b.rows.get("pairs", []) if r["devices"] == most])
    # The paired rounds' median where the run has them (side by side), else the two tables' rates.
    ratios = [paired[d][0] if d in paired else _ratio(b.headline(d, most, "paper"), yard.get((d, most)))
              for d in ("float32", "float64")]
    agents = {(r["dtype"], r["N"]): r for r in b.rows.get("agents", [])}
    a96 = agents.get(("float64", 96))
    a6 = agents.get(("float64", 6))
    # The alternating rounds' median ratio where the row has it (and its reference is N = 6).
    first = next((r["N"] for r in b.rows.get("agents", []) if r["dtype"] == "float64"), None)
    r96 = a96["vs_first"] if a96 and a96.get("vs_first") is not None and first == 6 else _ratio(a96, a6)
    swarm = {r["N"]: r for r in b.rows.get("swarm", []) if r["dtype"] == "float64"}
    ind = next((r for r in b.rows.get("independent", []) if r["dtype"] == "float64"), None)
    comp = [r["compile_s"] for r in b.rows.get("headline", []) if r["mode"] == HEADLINE_MODE
            and r.get("metrics") == "paper" and r.get("devices", 1) == most]
    return [
        _row("vs_yardstick", f"headline / yardstick, paper's three metrics, float32 and float64 ({most} device(s) "
             f"each; {'the median of the paired rounds' if paired else 'the headline and yardstick tables'})", BEFORE["vs_yardstick"], f">= {T['vs_yardstick']}x", ratios, lambda v: min(v) >= T["vs_yardstick"],
             lambda v: " / ".join(f"{x:.2f}x" for x in v)),
        _row("agents_96", "per-agent-step rate N = 96 / N = 6, float64; compile at N = 96", BEFORE["agents_96"],
             f">= {T['agents_96']}x, compile <= {T['compile_96_s']:.0f} s",
             [r96, a96["compile_s"] if a96 else None],
             lambda v: v[0] >= T["agents_96"] and v[1] <= T["compile_96_s"],
             lambda v: f"{v[0]:.2f}x (compile {v[1]:.1f} s)"),
        _row("swarm", "N = 1,000 and 10,000, sparse graph, float64 (agent-steps/s)", BEFORE["swarm"],
             f">= {_sci(T['swarm_f64'])} each", [_rate(swarm.get(1000)), _rate(swarm.get(10000))],
             lambda v: min(v) >= T["swarm_f64"], lambda v: " / ".join(f"{x:.3g}" for x in v)),
        _row("independent", "independent noise, float64 (agent-steps/s)", BEFORE["independent"],
             f">= {_sci(T['independent_f64'])}", [_rate(ind)], lambda v: v[0] >= T["independent_f64"],
             lambda v: f"{v[0]:.3g}" + (f" (its draws alone {ind['draws_alone']:.3g}: {100 * ind['draws_share']:.0f} % "
                                         "of its time)" if ind and ind.get("draws_share") is not None else "")),
        _row("compile_headline", f"compile of the headline group (`{HEADLINE_MODE}`, paper's three metrics, every "
             "device, slowest over dtypes)", BEFORE["compile_headline"], f"<= {T['compile_headline_s']:.0f} s",
             [max(comp) if comp else None], lambda v: v[0] <= T["compile_headline_s"], lambda v: f"{v[0]:.1f} s"),
    ]


def _scale_checks(b: Bench, add) -> None:
    sc = {r["check"]: r for r in b.rows.get("scale", [])}
    for every in (0, 1):
        r = sc.get(f"n48_steps20000_record{every}")
        add(f"scale_n48_{every}", f"memory estimate / peak, N = 48 x 20,000 steps, record_every = {every}",
            r["measured"] if r else None, "within 2x", lambda v: 0.5 < v < 2.0, lambda v: f"{v:.2f}x")
    rev = [sc[f"reverse6000_{k}"]["measured"] for k in ("None", "step", "nested") if f"reverse6000_{k}" in sc]
    add("scale_reverse", "reverse mode, 6,000 steps: XLA temp memory, nested checkpointing (< step < none)",
        rev[2] if len(rev) == 3 else None, "< 1.9 MiB and below the other two",
        lambda v: v < 2e6 / 2**20 and v < rev[1] < rev[0], lambda v: f"{v:.2f} MiB")
    r = sc.get("dry_run_100k")
    add("scale_dry_run", "the 100,000-variant study's dry run (plan only)", r["measured"] if r else None,
        "<= 60 s", lambda v: v <= 60.0, lambda v: f"{v:.1f} s")
    p = sc.get("paper_full") or {}
    add("scale_paper", "full `jaxtvfc paper`: files differing from the committed results/paper",
        p.get("measured"), "0", lambda v: v == 0, lambda v: f"{v:.0f} ({p.get('detail')}, {p.get('wall_s', 0):.0f} s)")


def _memory_checks(b: Bench, add) -> None:
    sm = b.rows.get("swarm_memory", [])
    worst = max(sm, key=lambda r: abs(r["estimate_over_peak"] - 1.0)) if sm else None
    at = f", N = {worst['N']:,}, record_every = {worst['record_every']}" if worst else ""
    add("swarm_memory", f"memory estimate / measured peak, thousands of agents (the farthest of {len(sm)} runs{at})",
        worst["estimate_over_peak"] if worst else None, f"within {100 * CHECKS['swarm_memory']:.0f} %",
        lambda v: abs(v - 1.0) <= CHECKS["swarm_memory"], lambda v: f"{v:.2f}x")
    rss = sorted(b.rows.get("memory", []), key=lambda r: r["V"])
    growth = None
    if len(rss) >= 2:
        lo, hi = rss[0], rss[-1]
        growth = max(hi["rss_mb"] - lo["rss_mb"] - (hi["table_mb"] - lo["table_mb"]), 0.0) / lo["rss_mb"]
    add("rss_flat", f"peak RSS flat in the variant count (growth beyond the result table, {rss[0]['V']:,} -> "
        f"{rss[-1]['V']:,} variants)" if len(rss) >= 2 else "peak RSS flat in the variant count",
        growth, f"<= {100 * CHECKS['rss_flat']:.0f} % of the smaller run's peak",
        lambda v: v <= CHECKS["rss_flat"], lambda v: f"{100 * v:.1f} %")


def checks(b: Bench) -> list:
    """The standing checks: ``{key, target, measured, text, required, status}`` from the rows."""
    out = []

    def add(key, name, value, required, ok, fmt):
        if value is None:
            out.append(dict(key=key, target=name, measured=None, required=required, status="not measured"))
        else:
            out.append(dict(key=key, target=name, measured=value, text=fmt(value), required=required,
                            status="met" if ok(value) else "not met"))

    for dname in ("float32", "float64"):
        add(f"scaling_{dname}", f"headline scaling: its 2-device rate / its 1-device rate on 1 core, {dname}",
            _ratio(b.headline(dname, 2), b.headline(dname, 1)), f">= {CHECKS['scaling']}x",
            lambda v: v >= CHECKS["scaling"], lambda v: f"{v:.2f}x")
    npr = next((r for r in b.rows.get("numpy", []) if r["case"] == "numpy_batched"), None)
    add("vs_numpy_batched", "headline / batched NumPy (float64)", _ratio(b.headline("float64"), npr),
        f">= {CHECKS['vs_numpy_batched']:.0f}x", lambda v: v >= CHECKS["vs_numpy_batched"], lambda v: f"{v:.1f}x")
    most = _most_devices(b)
    comp = [r["compile_s"] for r in b.rows.get("headline", []) if r.get("devices", 1) == most]
    add("compile_s", "compile per structure group (the slowest headline row on every device, both dtypes)",
        max(comp) if comp else None, f"< {CHECKS['compile_s']:.0f} s", lambda v: v < CHECKS["compile_s"],
        lambda v: f"{v:.1f} s")
    _memory_checks(b, add)
    _scale_checks(b, add)
    return out


# --------------------------------------------------------------------------------------------
# Report


def _cell(v) -> str:
    if isinstance(v, float):
        if not np.isfinite(v):
            return "-"
        return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.1e}"
    return "-" if v is None else str(v)


def table_lines(rows: list, columns: Sequence[str] = ()) -> list:
    """A Markdown table of ``rows`` (dicts) over ``columns`` (default: every key, in order)."""
    if not rows:
        return []
    cols = list(columns) or list(dict.fromkeys(k for r in rows for k in r))
    return (["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            + ["| " + " | ".join(_cell(r.get(c)) for c in cols) + " |" for r in rows])


def _status(t: dict) -> str:
    return t["status"] if t["status"] == "met" else f"**{t['status']}**"


def report(b: Bench, wall: float) -> str:
    """The Markdown report of a finished run."""
    L = [f"# jaxtvfc benchmark ({b.preset} preset)", ""]
    L += machine_lines(b.machine)
    L += ["", f"Whole benchmark: {wall:.0f} s (sections, in the order they ran: "
          + ", ".join(f"{k} {v:.0f} s" for k, v in b.wall.items()) + "). Rates are agent-steps/s = "
          "variants x agents x steps / wall time, compile excluded (reported on its own); variants/s "
          "counts complete 60 s runs. Rows beside the headline run fewer steps (column `n_steps`): the "
          "kernel is a `lax.scan`, so the rate is per step. A row with columns `reps` and `spread` is the "
          "fastest of `reps` timed calls of one compiled kernel (`timeit`'s rule, as the yardstick takes its best "
          "clean repetition); `spread` = the slowest call's time / the fastest's.", ""]
    for s in SECTIONS:
        rows = b.rows.get(s.name, [])
        L += [f"## {s.title}", ""]
        body = s.render(b, rows) if s.render else table_lines(rows, s.columns)
        if not rows and not b.notes.get(s.name):
            body = ["Skipped in this preset." if s.name in b.rows else "Not run (not among the sections asked for)."]
        if b.notes.get(s.name):
            L += [*b.notes[s.name], ""]
        L += body
        L.append("")
    L += ["## Targets", "", "`before`: the committed full run these targets were set against (2026-12-20); "
          "`measured`: this run.", "", "| figure | before | target | measured | |", "|---|---|---|---|---|"]
    for t in targets(b):
        L.append(f"| {t['target']} | {t['before']} | {t['required']} | {t.get('text', '-')} | {_status(t)} |")
    L += ["", "## Checks", "", "Standing criteria kept from earlier work, computed from the rows of this run.", "",
          "| check | measured | required | |", "|---|---|---|---|"]
    for t in checks(b):
        L.append(f"| {t['target']} | {t.get('text', '-')} | {t['required']} | {_status(t)} |")
    return "\n".join(L) + "\n"


def write_outputs(out: Path, b: Bench, wall: float, started: str, extra: Optional[dict] = None) -> tuple[str, dict]:
    """REPORT.md, throughput.csv and the manifest (``run_info.json``, last) of ``b`` under ``out``;
    returns the report's text and the numbers."""
    from jaxtvfc import io

    text = report(b, wall)
    rows = [dict(section=name, **r) for name, rr in b.rows.items() for r in rr]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    out.mkdir(parents=True, exist_ok=True)
    with io.atomic_path(out / "throughput.csv") as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys, restval="")
        w.writeheader()
        w.writerows(rows)
    io.atomic_write_text(out / "REPORT.md", text)
    data = dict(preset=b.preset, machine=b.machine, rows=b.rows, notes=b.notes, targets=targets(b), checks=checks(b),
                section_wall_s=b.wall, wall_s=wall, yardstick=str(b.yardstick) if b.yardstick else None,
                batch_sizes=list(b.batch_sizes), **(extra or {}))
    # The manifest core of jaxtvfc.io (format, command, times, provenance incl. the git revision),
    # written last: its presence marks a complete run.
    io.write_manifest(out / io.MANIFEST, io.finish_manifest(io.new_manifest("bench", started=started, **data)))
    return text, data

