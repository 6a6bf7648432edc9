r"""``jaxtvfc bench``: the throughput of what users run, beside its comparators, in one run.

Writes ``REPORT.md``, ``throughput.csv`` (one row per measurement) and ``run_info.json`` (every
number, the machine, the timings) under ``--out`` (default ``results/bench``; ``--quick``:
``results/quick/bench``) and prints the report. Everything below comes from one process on one
machine, so the ratios are meaningful even where the absolute rates are not:

* **headline**: the shipped strength x gain sweep (``sweeps/studies/strength_x_gain.toml``: common
  noise, additive attack on agent 1, ``kappa_g`` swept, one structure group per resilience mode;
  N = 6, 60 s at dt = 0.01), planned by :func:`jaxtvfc.sweep.plan` and run chunk by chunk by
  :func:`jaxtvfc.sweep.run.run_chunks` (the code path of ``jaxtvfc sweep``), in agent-steps/s and
  variants/s (full 6000-step runs), float64 and float32, with the compile time of every structure
  group on its own; the headline group also with the paper's three metrics and with every metric
  as the spec's ``metrics`` list (a sweep computes what its list needs). The shipped grid (8 x 8
  points per mode) is too small for a stable rate, so the full preset runs the same axes with
  more points (:func:`workload_plan`); the report says how many;
* beside it (the sweep's kernel, :func:`jaxtvfc.engine.run` with the options the sweep passes,
  on the headline group's Params, fewer steps: the kernel is a ``lax.scan``, so its cost per step
  is constant): the independent-noise rate, N in {6, 24, 96} and up to 10,000, the SIMD width, a
  batch-size scan up to ``--max-batch`` (1e6 on a GPU, memory checked up front with
  :mod:`jaxtvfc.resources`), the engines side by side;
* the batched NumPy implementation (:mod:`jaxtvfc.analysis.numpy_batched`) on the same work, with
  a check that it agrees with the kernel on the same noise;
* the yardstick ``../shared/perf/proto_jax.py`` (outside the repository; run as subprocesses, its
  best single-process layout in float32 and float64 and the 2-device run), when it is there;
* peak RSS of fresh subprocesses, the scale checks, and where the step's arithmetic comes from
  (the optimized HLO of the headline kernel and of the yardstick, by source function);
* the targets row by row and the standing checks, each with its measured value and *met* /
  *not met*, computed.

Only public entry points are timed (the sweep path and :func:`jaxtvfc.engine.run`), and nothing
is read from the test suite, so the bench runs the same from a checkout and from an installed
wheel (the yardstick and the full paper's comparison with ``results/paper`` need a checkout).

Sections. Each part of the report is a :class:`Section` in :data:`SECTIONS`: a ``measure``
function ``(Bench) -> list of row dicts`` and an optional ``render`` ``(Bench, rows) -> lines``
(default: a table of the rows), registered by :func:`section` in report order. They live in
``bench_sweep`` (headline and the sweep's kernel), ``bench_compare`` (engines, NumPy, yardstick),
``bench_memory`` (memory and scale) and ``bench_hlo`` (the attribution); ``bench_report`` turns
the rows into the targets, the checks and the files.

Float64 is enabled by the CLI before this module is imported; float32 rows run with x64 off
(what ``jaxtvfc sweep --float32`` does), so the plan, the Params and the kernel are float32.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Optional

# Importing the section modules registers their sections, in this (report) order.
from jaxtvfc.analysis import bench_sweep, bench_compare, bench_memory, bench_hlo  # noqa: F401
from jaxtvfc.analysis.bench_core import (
    BATCH_SIZES, HEADLINE_MODE, MAX_BATCH, METRIC_LISTS, PAPER_METRICS, PRESETS, SECTIONS, SPEC, YARDSTICK,
    YARDSTICK_ARGS, Bench, Section, describe_machine, device_note, headline_group, metric_list, precision, section,
    twin_groups, workload_document, workload_plan,
)
from jaxtvfc.analysis.bench_compare import find_yardstick, measure_pairs, measure_yardstick, pair_medians
from jaxtvfc.analysis.bench_hlo import hlo_inventory, step_attribution
from jaxtvfc.analysis.bench_report import BEFORE, CHECKS, TARGETS, checks, report, table_lines, targets, write_outputs
from jaxtvfc.analysis.bench_sweep import plan_batch_sizes
from jaxtvfc.analysis.bench_timing import (
    COMPILE_EVENTS, ENGINE_CASES, CompileClock, KernelCall, NoiseCall, alternate, chunk_params, engine_rate,
    kernel_rate, noise_keys, one_core, paired_ratios, timed,
)

__all__ = [
    "BATCH_SIZES", "BEFORE", "CHECKS", "COMPILE_EVENTS", "DEFAULT_OUT", "DEVICE_OUT", "ENGINE_CASES", "HEADLINE_MODE",
    "MAX_BATCH", "METRIC_LISTS", "PAPER_METRICS", "PRESETS", "QUICK_OUT", "RUN_FIRST", "SECTIONS", "SPEC", "TARGETS",
    "YARDSTICK", "YARDSTICK_ARGS", "Bench", "CompileClock", "KernelCall", "NoiseCall", "Section", "alternate", "check_preset",
    "checks", "chunk_params", "describe_machine", "device_note", "engine_rate", "find_yardstick", "headline_group",
    "hlo_inventory", "kernel_rate", "main", "measure_pairs", "measure_yardstick", "metric_list", "noise_keys",
    "one_core", "pair_medians", "paired_ratios", "plan_batch_sizes", "precision", "report", "run", "run_order",
    "section", "step_attribution", "table_lines", "targets", "timed",
    "twin_groups", "update_sections", "workload_document", "workload_plan",
]

DEFAULT_OUT = "results/bench"
QUICK_OUT = "results/quick/bench"  # gitignored: a smoke run never overwrites the committed report
DEVICE_OUT = "results/device/bench"


def check_preset(preset: str, machine: dict) -> None:
    """Refuse the ``device`` preset without an accelerator (its sizes, B = 1e6, are for a GPU/TPU:
    on a CPU they would run for hours).

    Raises:
        ResourceError: on ``--preset``, naming the devices found and what to run instead.
    """
    from jaxtvfc.resources import ResourceError

    if preset == "device" and not machine["accelerator"]:
        devs = [f"{d['platform']} ({d['kind']})" for d in machine.get("devices", [])]
        found = ", ".join(f"{sum(1 for e in devs if e == d)} x {d}" for d in dict.fromkeys(devs)) or "no devices"
        raise ResourceError("--preset", f"device needs an accelerator (GPU or TPU); JAX found {found} here, "
                            "and its sizes (B = 1e6) would run for hours on CPU: run `jaxtvfc bench` (full) "
                            "or `jaxtvfc bench --quick` here")


def run(out, preset: str = "full", log=print, max_batch: Optional[int] = None, yardstick=None,
        sections: Optional[Sequence[str]] = None) -> dict:
    """Run the benchmark with a preset (``full``, ``quick``, ``device`` or ``tiny``); returns the numbers.

    Args:
        out: output directory.
        preset: sizes (:data:`PRESETS`).
        log: progress lines.
        max_batch: the largest batch of the batch-size scan (default: by preset and device,
            :data:`MAX_BATCH`).
        yardstick: path of ``proto_jax.py`` (default: :func:`find_yardstick`).
        sections: run only these sections (default: all of :data:`SECTIONS`).

    Raises:
        ResourceError: on ``--max-batch`` (see :func:`plan_batch_sizes`).
    """
    from jaxtvfc import io

    started = io.now()
    t_start = time.perf_counter()
    machine = describe_machine()
    check_preset(preset, machine)
    sizes, size_notes = plan_batch_sizes(preset, machine, max_batch)  # up front: refuse before measuring
    ypath, looked = find_yardstick(yardstick)
    machine["yardstick_looked"] = looked
    b = Bench(preset, PRESETS[preset], log, machine, sizes, ypath)
    for line in size_notes:
        b.note("batch", line)
    log(f"jaxtvfc bench ({preset}): {machine['cpu']}, {machine['cores']} cores, JAX {machine['jax']}, "
        f"{machine['device_note']}")
    for s in run_order(SECTIONS):
        if sections is not None and s.name not in sections:
            continue
        log(f"{s.name}:")
        t0 = time.perf_counter()
        b.rows[s.name] = s.measure(b)
        b.wall[s.name] = time.perf_counter() - t0
    text, data = write_outputs(Path(out), b, time.perf_counter() - t_start, started)
    log("")
    log(text)
    return data


RUN_FIRST = ("headline", "yardstick", "pairs")
"""Sections measured first, in this order, the others after them in :data:`SECTIONS`' order (the
report keeps that order). The targets' ratio divides the headline's rate by the yardstick's, and
this VM's speed drifts by tens of percent within an hour (``docs/bench.md``, round 4): measured
one after the other, the two rates are a minute apart rather than ten; the ``pairs`` section then
times the two in turn, round by round (seconds apart), and the targets read its median."""


def run_order(sections: Sequence) -> list:
    """``sections`` with :data:`RUN_FIRST` first."""
    first = [s for name in RUN_FIRST for s in sections if s.name == name]
    return first + [s for s in sections if s.name not in RUN_FIRST]


def update_sections(out, names: Sequence[str], log=print) -> str:
    """Measure the sections ``names`` again into the finished benchmark in ``out`` (its
    ``run_info.json``), leaving every other row as it was, and rewrite its report; each updated
    section says when it was measured (no names: the report is only redrawn). For a section whose
    first reading was wrong: rerunning the whole benchmark would move every other number with the
    machine's speed.

    Raises:
        ValueError: ``out`` holds no finished benchmark, or a name is not a section.
    """
    from jaxtvfc import io

    out = Path(out)
    prev = json.loads((out / io.MANIFEST).read_text())
    unknown = [n for n in names if n not in {s.name for s in SECTIONS}]
    if prev.get("command") != "bench" or unknown:
        raise ValueError(f"update_sections: {out} holds no finished benchmark" if not unknown
                         else f"update_sections: no section {unknown}; sections are {[s.name for s in SECTIONS]}")
    b = Bench(prev["preset"], PRESETS[prev["preset"]], log, prev["machine"], tuple(prev["batch_sizes"]),
              Path(prev["yardstick"]) if prev.get("yardstick") else None,
              rows=dict(prev["rows"]), notes=dict(prev["notes"]), wall=dict(prev["section_wall_s"]))
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for s in SECTIONS:
        if s.name in names:
            log(f"{s.name}:")
            b.notes[s.name] = []
            t0 = time.perf_counter()
            b.rows[s.name] = s.measure(b)
            b.wall[s.name] = time.perf_counter() - t0
            b.note(s.name, f"Measured again on {when} (`bench.update_sections`); the other sections are from the "
                   f"run that started {prev['started']}.")
    updated = list(prev.get("updated", [])) + ([dict(sections=list(names), at=when)] if names else [])
    return write_outputs(out, b, prev["wall_s"], prev["started"], extra=dict(updated=updated))[0]


def _previous_preset(out: Path) -> Optional[str]:
    for name in ("run_info.json", "bench.json"):  # bench.json: the manifest's name in older reports
        try:
            return json.loads((out / name).read_text()).get("preset")
        except (OSError, ValueError, AttributeError):
            continue
    return None


def main(args) -> int:
    """CLI entry (``jaxtvfc bench [--out DIR] [--quick | --preset P] [--force] [--max-batch B]
    [--yardstick PATH]``).

    ``--quick`` writes to ``results/quick/bench`` by default and refuses a directory holding a full
    benchmark unless ``--force``; ``--out`` is probed writable and ``--max-batch`` checked against
    the device's memory before anything is measured.
    """
    from jaxtvfc import io

    preset = getattr(args, "preset", None) or ("quick" if getattr(args, "quick", False) else "full")
    if getattr(args, "quick", False) and preset != "quick":
        from jaxtvfc.resources import ResourceError

        raise ResourceError("--preset", f"--quick is --preset quick; got --preset {preset} beside it")
    quick = preset == "quick"
    out = Path(getattr(args, "out", None) or {"quick": QUICK_OUT, "device": DEVICE_OUT}.get(preset, DEFAULT_OUT))
    check_preset(preset, describe_machine())  # before anything is written or measured
    io.check_out_dir(out, create=False)
    if quick and not getattr(args, "force", False) and _previous_preset(out) == "full":
        raise io.OutputError("--out", f"{out} holds a full benchmark (preset = full); --quick would overwrite "
                             f"it: choose another --out (the default for --quick is {QUICK_OUT}) or pass --force")
    io.check_out_dir(out)
    run(out, preset, max_batch=getattr(args, "max_batch", None), yardstick=getattr(args, "yardstick", None))
    return 0
