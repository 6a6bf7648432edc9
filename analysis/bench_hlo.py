"""Where the step's arithmetic comes from: the optimized HLO of a kernel, counted by source function.

XLA's optimized module keeps, for every instruction, the JAX source location that emitted it
(``metadata={op_name=... stack_frame_id=N}``, resolved through the module's ``FileNames``,
``FunctionNames``, ``FileLocations`` and ``StackFrames`` tables). :func:`step_attribution` walks
the body of the module's main ``while`` loop (the time scan: one iteration is one step), descends
into the fusions, calls and loops it reaches, and adds each arithmetic instruction's element count
(elements written: one per output element, a transcendental counting one like an add; data
movement such as slices, broadcasts, copies and tuples excluded) to the function that contains its
innermost source line, found with :mod:`ast` over the source file (the innermost named function
around the line, qualified: ``outer.inner``). Divided by the agent-steps one iteration advances, the counts are
element-ops per agent-step, by element type.

The kernels are compiled in fresh processes that dump their optimized HLO (``--xla_dump_to``):
the headline group's first chunk through the sweep path (:func:`jaxtvfc.sweep.run.run_chunks`),
and the yardstick.
"""

from __future__ import annotations

import ast
import functools
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, NamedTuple, Optional

import numpy as np

from jaxtvfc.analysis.bench_core import HEADLINE_MODE, YARDSTICK_ARGS, Bench, section

SHAPE_OPS = frozenset(
    """parameter constant bitcast get-tuple-element tuple broadcast slice fusion copy transpose
    concatenate iota reshape gather while conditional call dynamic-slice dynamic-update-slice
    custom-call pad copy-start copy-done async-start async-done async-update opt-barrier
    after-all partition-id replica-id""".split()
)
"""Opcodes that move or name data rather than compute on it (not counted)."""

_INSTR = re.compile(r"^\s+(?:ROOT )?%([\w.\-]+) = (.+?) ([a-z][\w\-]*)\((.*)$")
_COMP = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{\s*$")
_ARRAY = re.compile(r"^(\w+)\[([\d,]*)\]")
_CALLED = re.compile(r"\b(calls|body|condition|to_apply|true_computation|false_computation)=%([\w.\-]+)")
_BRANCHES = re.compile(r"branch_computations=\{([^}]*)\}")
_FRAME = re.compile(r"stack_frame_id=(\d+)")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
_TABLE_ROW = re.compile(r"^(\d+) (.*)$")
_KV = re.compile(r"(\w+)=(\d+)")
_COMBINERS = frozenset("reduce reduce-window map sort scatter select-and-scatter all-reduce reduce-scatter".split())
"""Opcodes whose ``to_apply`` computation is a per-element combiner: the op is counted, not its body."""


class Instr(NamedTuple):
    """One HLO instruction: name, element type (``None`` for a tuple), elements, opcode, the rest."""

    name: str
    dtype: Optional[str]
    elements: int
    opcode: str
    rest: str


class HloModule(NamedTuple):
    """A parsed optimized HLO module: computations, the source tables, and its partition count."""

    comps: dict
    files: dict
    functions: dict
    locations: dict
    frames: dict
    num_partitions: int


def _instr(m: re.Match) -> Instr:
    name, typ, opcode, rest = m.groups()
    a = _ARRAY.match(typ)
    if a is None:
        return Instr(name, None, 0, opcode, rest)
    dims = [int(v) for v in a.group(2).split(",") if v]
    return Instr(name, a.group(1), int(np.prod(dims)) if dims else 1, opcode, rest)


def parse_hlo(text: str) -> HloModule:
    """Parse the text of an optimized HLO module (``Compiled.as_text()`` or an XLA dump)."""
    comps: dict = {}
    tables: dict = {k: {} for k in ("FileNames", "FunctionNames", "FileLocations", "StackFrames")}
    current, table = None, None
    for line in text.splitlines():
        if line in tables:
            table, current = line, None
            continue
        if table is not None:
            row = _TABLE_ROW.match(line)
            if row:
                tables[table][int(row.group(1))] = row.group(2)
                continue
            table = None
        c = _COMP.match(line)
        if c and not line.startswith(" "):
            current = comps.setdefault(c.group(1), [])
            continue
        if current is not None:
            m = _INSTR.match(line)
            if m:
                current.append(_instr(m))
    parts = re.search(r"num_partitions=(\d+)", text.split("\n", 1)[0])
    kv = lambda s: {k: int(v) for k, v in _KV.findall(s)}  # noqa: E731
    return HloModule(comps, {k: v.strip('"') for k, v in tables["FileNames"].items()},
                     {k: v.strip('"') for k, v in tables["FunctionNames"].items()},
                     {k: kv(v) for k, v in tables["FileLocations"].items()},
                     {k: kv(v) for k, v in tables["StackFrames"].items()}, int(parts.group(1)) if parts else 1)


def _called(ins: Instr) -> list:
    names = [n for kind, n in _CALLED.findall(ins.rest) if not (kind == "to_apply" and ins.opcode in _COMBINERS)]
    br = _BRANCHES.search(ins.rest)
    if br:
        names += [s.strip().lstrip("%") for s in br.group(1).split(",") if s.strip()]
    return names


@functools.lru_cache(maxsize=64)
def _functions_in(path: str) -> tuple:
    """``((first line, last line, qualified name), ...)`` of every named function of ``path``, nested
    ones as ``outer.inner`` and methods as ``Class.method`` (empty when it cannot be read or parsed)."""
    try:
        tree = ast.parse(Path(path).read_text())
    except (OSError, SyntaxError, ValueError):
        return ()
    out = []

    def visit(node, prefix: str) -> None:
        for sub in ast.iter_child_nodes(node):
            if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{sub.name}"
                if not isinstance(sub, ast.ClassDef):
                    out.append((sub.lineno, sub.end_lineno or sub.lineno, name))
                visit(sub, name + ".")
            else:
                visit(sub, prefix)

    visit(tree, "")
    return tuple(out)


def function_of(path: str, line: int, fallback: str = "?") -> str:
    """The innermost named function of ``path`` (qualified: ``outer.inner``, ``Class.method``;
    lambdas count as the function around them) whose body holds ``line``; ``<module>`` outside
    every function; ``fallback`` when the file cannot be read."""
    found = _functions_in(path)
    if not found:
        return fallback
    holding = [(b - a, name) for a, b, name in found if a <= line <= b]
    return min(holding)[1] if holding else "<module>"


def _source(mod: HloModule, ins: Instr) -> tuple:
    """``(file, function)`` of the innermost source line of ``ins`` (``("", "(no source line)")``)."""
    f = _FRAME.search(ins.rest)
    frame = mod.frames.get(int(f.group(1))) if f else None
    loc = mod.locations.get(frame["file_location_id"]) if frame else None
    if not loc:
        return "", "(no source line)"
    path = mod.files.get(loc["file_name_id"], "?")
    return path, function_of(path, loc["line"], mod.functions.get(loc["function_name_id"], "?"))


def _walk(mod: HloModule, comp: str, mult: float, acc: dict, stats: dict) -> None:
    for ins in mod.comps.get(comp, []):
        called = _called(ins)
        if called:
            trip = _TRIP.search(ins.rest) if ins.opcode == "while" else None
            stats["fusions"] += ins.opcode == "fusion"
            for c in called:
                _walk(mod, c, mult * (int(trip.group(1)) if trip else 1), acc, stats)
            if ins.opcode not in _COMBINERS:
                continue
        if ins.opcode in SHAPE_OPS or ins.dtype is None:
            continue
        kind = ins.dtype if ins.dtype in ("f64", "f32", "pred") else "int"
        row = acc.setdefault(_source(mod, ins), {})
        row[kind] = row.get(kind, 0.0) + ins.elements * mult


def _body_counts(mod: HloModule, body: str) -> tuple:
    acc: dict = {}
    stats = dict(fusions=0)
    _walk(mod, body, 1.0, acc, stats)
    return acc, stats


def main_loop(mod: HloModule) -> Optional[tuple]:
    """``(while instruction, body computation)`` of the module's largest loop by the element-ops
    of one iteration (the time scan of a kernel), or None when it has no loop."""
    best, size = None, -1.0
    for instrs in mod.comps.values():
        for ins in instrs:
            if ins.opcode == "while":
                body = re.search(r"\bbody=%([\w.\-]+)", ins.rest)
                if body:
                    acc, _ = _body_counts(mod, body.group(1))
                    total = sum(sum(r.values()) for r in acc.values())
                    if total > size:
                        best, size = (ins, body.group(1)), total
    return best


def _display(path: str) -> str:
    """A source file as the report names it: relative to the package for the package's own files."""
    parts = Path(path).parts
    if "jaxtvfc" in parts:
        return "/".join(parts[len(parts) - 1 - parts[::-1].index("jaxtvfc"):])
    return Path(path).name


def step_attribution(text: str, agent_steps: int | float) -> dict:
    """Element-ops per agent-step of one iteration of the main loop of the optimized module ``text``
    (:func:`main_loop`), by source function and element type.

    Args:
        text: the optimized HLO module's text.
        agent_steps: agent-steps one iteration advances on one partition (variants per device x
            agents; the module's ``num_partitions`` is read from its header, so pass the whole
            chunk's agent-steps and they are divided by it).

    Returns:
        ``dict(rows=[dict(file, function, ops={kind: per agent-step}, total)], total={kind: ...},
        fused_loops, loops, num_partitions)``, rows by decreasing total; the rows sum to the total.

    Raises:
        ValueError: the module has no loop.
    """
    mod = parse_hlo(text)
    found = main_loop(mod)
    if found is None:
        raise ValueError("step_attribution: the module has no while loop")
    acc, stats = _body_counts(mod, found[1])
    per = agent_steps / mod.num_partitions
    rows: list[dict[str, Any]] = [dict(file=_display(f), function=fn, ops={k: v / per for k, v in ops.items()},
                                       total=sum(ops.values()) / per) for (f, fn), ops in acc.items()]
    rows.sort(key=lambda r: -float(r["total"]))
    total: dict = {}
    for ops in (r["ops"] for r in rows):
        for k, v in ops.items():
            total[k] = total.get(k, 0.0) + v
    loops = sum(1 for instrs in mod.comps.values() for i in instrs if i.opcode == "while")
    return dict(rows=rows, total=total, fused_loops=stats["fusions"], loops=loops, num_partitions=mod.num_partitions)


def hlo_inventory(hlo_text: str, per: int | float) -> dict:
    """Arithmetic of a whole optimized HLO module per ``per`` (agent-steps): element-ops by element
    type (``f64``, ``f32``, integer, predicate; data movement excluded, :data:`SHAPE_OPS`) and the
    number of fused loops (kernels) in the module."""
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
        if op in SHAPE_OPS:
            continue
        n = int(np.prod([int(v) for v in shp.split(",") if v])) if shp else 1
        kind = dt if dt in ("f64", "f32") else ("pred" if dt == "pred" else "int")
        inv[kind] = inv.get(kind, 0.0) + n / per
    return dict(ops=inv, kernels=kernels)


# --------------------------------------------------------------------------------------------
# Dumping a kernel's optimized HLO from a fresh process


def dump_main_module(cmd: list, cwd: Optional[str] = None, timeout: int = 900) -> tuple[str, str]:
    """Run ``cmd`` (a Python process) with XLA dumping every optimized module it compiles, the
    persistent compile cache off; returns ``(the optimized text of the module with the largest main
    loop, the command's stdout)``.

    Raises:
        RuntimeError: the command failed or compiled no module with a loop.
    """
    with tempfile.TemporaryDirectory(prefix="jaxtvfc-hlo-") as tmp:
        flags = os.environ.get("XLA_FLAGS", "").split() + [f"--xla_dump_to={tmp}", "--xla_dump_hlo_as_text"]
        env = dict(os.environ, XLA_FLAGS=" ".join(flags), JAXTVFC_XLA_CACHE="off")
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=cwd, env=env)
        if r.returncode != 0:
            raise RuntimeError(f"exit {r.returncode}: {r.stderr.strip()[-300:]}")
        best, size = None, -1.0
        for p in Path(tmp).glob("*after_optimizations.txt"):
            text = p.read_text()
            if " while(" not in text:
                continue
            mod = parse_hlo(text)
            found = main_loop(mod)
            if found is not None:
                acc, _ = _body_counts(mod, found[1])
                total = sum(sum(v.values()) for v in acc.values())
                if total > size:
                    best, size = text, total
        if best is None:
            raise RuntimeError("no optimized module with a loop was dumped")
        return best, r.stdout


_HEADLINE_SCRIPT = r"""
import json, sys
import jax
if sys.argv[1] == "float64":
    jax.config.update("jax_enable_x64", True)
from jaxtvfc.analysis import bench
from jaxtvfc.resources import memory_budget
from jaxtvfc.sweep import run as sweep_run
points = None if sys.argv[2] == "none" else int(sys.argv[2])
spec, pl = bench.workload_plan(points=points, modes=(bench.HEADLINE_MODE,), metrics=sys.argv[3])
K = sweep_run.choose_chunk_size(pl, memory_budget())
ctx = sweep_run.SweepContext.build(spec, K, pl)
c = ctx.chunks[0]
sweep_run.run_chunks(ctx, [c], lambda _c, f: None)
g = bench.headline_group(pl)
print(json.dumps(dict(rows=c["stop"] - c["start"], N=g.config.n_agents)))
"""


def headline_attribution(dname: str, points: Optional[int], metrics: str = "paper") -> dict:
    """:func:`step_attribution` of the headline group's kernel as the sweep runs its first chunk."""
    cmd = [sys.executable, "-c", _HEADLINE_SCRIPT, dname, str(points).lower(), metrics]
    text, out = dump_main_module(cmd)
    d = json.loads(out.strip().splitlines()[-1])
    return dict(step_attribution(text, d["rows"] * d["N"]), variants=d["rows"], N=d["N"])


_AGENTS_SCRIPT = r"""
import json, sys
import jax
if sys.argv[1] == "float64":
    jax.config.update("jax_enable_x64", True)
from jaxtvfc import engine
from jaxtvfc.analysis import bench
N, B = int(sys.argv[2]), int(sys.argv[3])
spec, pl = bench.workload_plan(modes=(bench.HEADLINE_MODE,), n_agents=N)
g = bench.headline_group(pl)
bench.KernelCall(spec, g, B, 20, "common")
kind = engine.choose_engine(g.config)
print(json.dumps(dict(N=N, kind=kind, rows=min(B, engine.swarm_lanes(g.config)) if kind == "swarm" else B)))
"""


def agents_attribution(dname: str, N: int, B: int) -> dict:
    """:func:`step_attribution` of the agents section's kernel at ``N`` agents (the headline group
    with ``scenario.n_agents = N``, the study's list, common noise, ``B`` variants: the engine
    :func:`~jaxtvfc.engine.choose_engine` picks, and for ``swarm`` its compiled call of
    :func:`~jaxtvfc.engine.swarm_lanes` variants), compiled in a fresh process."""
    cmd = [sys.executable, "-c", _AGENTS_SCRIPT, dname, str(N), str(B)]
    text, out = dump_main_module(cmd)
    d = json.loads(out.strip().splitlines()[-1])
    return dict(step_attribution(text, d["rows"] * d["N"]), variants=d["rows"], N=d["N"], engine=d["kind"])


def yardstick_attribution(path: Path, dname: str, B: int = 2000, T: int = 200) -> dict:
    """:func:`step_attribution` of the yardstick's best single-process layout on one device."""
    cmd = [sys.executable, str(path), *YARDSTICK_ARGS, "--B", str(B), "--T", str(T), "--reps", "1", "--budget", "1"]
    if dname == "float64":
        cmd.append("--x64")
    text, out = dump_main_module(cmd, cwd=str(path.parent))
    d = json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])
    N = round(d["agent_steps_per_s"] * d["best_s"] / (d["B"] * d["T"]))
    return dict(step_attribution(text, d["B"] * N), variants=d["B"], N=N)


# --------------------------------------------------------------------------------------------
# The section

TOP = 12
"""Functions listed per kernel in the report (the rest summed in one row)."""


def _rows_of(kernel: str, dname: str, att: dict) -> list:
    total = sum(att["total"].values())
    return [dict(kernel=kernel, dtype=dname, function=r["function"], file=r["file"], total=r["total"],
                 share=r["total"] / total, **{k: r["ops"].get(k, 0.0) for k in ("f64", "f32", "int", "pred")},
                 fused_loops=att["fused_loops"], variants=att["variants"], N=att["N"],
                 num_partitions=att["num_partitions"]) for r in att["rows"]]


def _render_agents(rows: list) -> list:
    """The agents kernels side by side: per function, element-ops per agent-step at each N and the
    difference of the last N from the first (largest first)."""
    L: list = []
    for dname in dict.fromkeys(r["dtype"] for r in rows):
        mine = [r for r in rows if r["dtype"] == dname]
        Ns = list(dict.fromkeys(r["N"] for r in mine))
        if len(Ns) < 2:
            continue
        by = {N: {(r["file"], r["function"]): r["total"] for r in mine if r["N"] == N} for N in Ns}
        eng = {r["N"]: r["engine"] for r in mine}
        loops = {r["N"]: r["fused_loops"] for r in mine}
        tot = {N: sum(by[N].values()) for N in Ns}
        first, last = Ns[0], Ns[-1]
        keys = sorted(set().union(*by.values()), key=lambda k: -(by[last].get(k, 0.0) - by[first].get(k, 0.0)))
        L += [f"**The agents section's kernels, {dname}** (the headline group with `scenario.n_agents` set, the "
              f"study's list, common noise; each on the engine `choose_engine` picks): element-ops per agent-step "
              + ", ".join(f"N = {N} (`{eng[N]}`, {loops[N]} fused loops): {tot[N]:,.0f}" for N in Ns)
              + f"; N = {last} / N = {first}: {tot[last] / tot[first]:.2f}x the arithmetic per agent-step.", "",
              "| function | file | " + " | ".join(f"N = {N}" for N in Ns) + f" | N = {last} - N = {first} |",
              "|---|---|" + "---|" * (len(Ns) + 1)]
        for k in keys[:TOP]:
            L.append(f"| `{k[1]}` | {k[0]} | " + " | ".join(f"{by[N].get(k, 0.0):,.1f}" for N in Ns)
                     + f" | {by[last].get(k, 0.0) - by[first].get(k, 0.0):+,.1f} |")
        rest = keys[TOP:]
        if rest:
            L.append(f"| ({len(rest)} other functions) | | " + " | ".join(
                f"{sum(by[N].get(k, 0.0) for k in rest):,.1f}" for N in Ns)
                + f" | {sum(by[last].get(k, 0.0) - by[first].get(k, 0.0) for k in rest):+,.1f} |")
        L.append("")
    return L


def _render_attribution(b: Bench, rows: list) -> list:
    L: list = []
    agents = [r for r in rows if r["kernel"].startswith("agents")]
    rows = [r for r in rows if not r["kernel"].startswith("agents")]
    for kernel, dname in dict.fromkeys((r["kernel"], r["dtype"]) for r in rows):
        mine = [r for r in rows if r["kernel"] == kernel and r["dtype"] == dname]
        tot = {k: sum(r[k] for r in mine) for k in ("f64", "f32", "int", "pred")}
        first = mine[0]
        L += [f"**{kernel}, {dname}** ({first['variants']:,} variants x {first['N']} agents per iteration on "
              f"{first['num_partitions']} partition(s); {first['fused_loops']} fused loops in the step): "
              + ", ".join(f"{v:,.0f} {k}" for k, v in tot.items() if v) + " element-ops per agent-step.", "",
              "| function | file | element-ops per agent-step | share |", "|---|---|---|---|"]
        for r in mine[:TOP]:
            L.append(f"| `{r['function']}` | {r['file']} | {r['total']:,.1f} | {100 * r['share']:.1f} % |")
        rest = mine[TOP:]
        if rest:
            L.append(f"| ({len(rest)} other functions) | | {sum(r['total'] for r in rest):,.1f} | "
                     f"{100 * sum(r['share'] for r in rest):.1f} % |")
        L.append("")
    if rows:
        L.append("Element-ops: elements written by the arithmetic instructions of one iteration of the "
                 "optimized module's main loop (the step; fusions, calls and inner loops included, data movement "
                 "excluded; a transcendental counts one), per agent-step of the variants, each attributed to the "
                 "innermost named function holding its innermost source line (HLO metadata, `ast` over the file). "
                 "The `_loop` row of the headline kernel is not a model function: instructions whose only frame on "
                 "record is the kernel's time-scan line, mostly products by baked constants that XLA merged with the "
                 "constant's broadcast (op name `mul;broadcast_in_dim`) and, where the metric groups need it, the "
                 "divergence freeze's selects (`docs/bench.md`, Round 4, fourth pass).")
        L.append("")
    return L + _render_agents(agents)


@section("attribution", "Where the step's arithmetic comes from: the optimized step by source function",
         render=_render_attribution)
def measure_attribution(b: Bench) -> list:
    """The headline group's kernel (the paper's three metrics, the first chunk through the sweep
    path) and the yardstick (its best layout, one device), and the agents section's kernels at the
    preset's ``attribution_agents`` (N = 6 and 96: where the per-agent-step gap comes from), each
    compiled in a fresh process that dumps its optimized HLO; :func:`step_attribution` of each."""
    rows = []
    for dname in b.P.get("attribution_dtypes", ()):
        try:
            att = headline_attribution(dname, b.P["points"])
            rows += _rows_of(f"headline ({HEADLINE_MODE}, the paper's three metrics)", dname, att)
            b.log(f"  headline {dname}: {sum(att['total'].values()):,.0f} element-ops per agent-step")
        except (RuntimeError, subprocess.TimeoutExpired, ValueError) as err:
            b.note("attribution", f"The headline kernel's attribution failed ({dname}): {err}")
        if b.yardstick is None:
            continue
        try:
            att = yardstick_attribution(b.yardstick, dname)
            rows += _rows_of("yardstick (soa tuple, crn)", dname, att)
            b.log(f"  yardstick {dname}: {sum(att['total'].values()):,.0f} element-ops per agent-step")
        except (RuntimeError, subprocess.TimeoutExpired, ValueError, KeyError) as err:
            b.note("attribution", f"The yardstick's attribution failed ({dname}): {err}")
    agents = b.P.get("attribution_agents", ())
    for dname in b.P.get("attribution_agents_dtypes", ()):
        for N in agents:
            try:
                att = agents_attribution(dname, N, b.P["agents_B"])
                rows += [dict(r, engine=att["engine"]) for r in _rows_of(f"agents N = {N}", dname, att)]
                b.log(f"  agents N = {N} {dname} ({att['engine']}): {sum(att['total'].values()):,.0f} "
                      "element-ops per agent-step")
            except (RuntimeError, subprocess.TimeoutExpired, ValueError) as err:
                b.note("attribution", f"The agents kernel's attribution failed (N = {N}, {dname}): {err}")
    if not b.P.get("attribution_dtypes"):
        b.note("attribution", "Skipped in this preset.")
    return rows
