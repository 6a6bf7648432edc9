"""Memory and scale: peak RSS in the variant count, and the checks too large for a test suite.

Sections (in report order): ``memory`` (peak RSS of fresh processes at two variant counts) and
``scale`` (a long recorded run's memory estimate against its peak, reverse mode's temporary
memory with and without checkpointing, the 100,000-variant study's dry run, and the full
``jaxtvfc paper`` against the committed ``results/paper``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jaxtvfc import io
from jaxtvfc.analysis.bench_core import Bench, section

_RSS_SCRIPT = r"""
import json, resource, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxtvfc.analysis import bench
from jaxtvfc import engine
V, chunk, steps = {V}, {chunk}, {steps}
spec, pl = bench.workload_plan(modes=(bench.HEADLINE_MODE,))
g = bench.headline_group(pl)
base = bench.chunk_params(g, chunk)
def peak_mb():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
before = peak_mb()
res = engine.run(g.config, lambda a, b: engine.take(base, 0, b - a), bench.noise_keys(spec, 0, 1, "common"), batch=V,
                 vary=g.varying, noise="common", chunks=chunk, record=engine.Record(n_steps=steps)).summary
table = sum(np.asarray(x).nbytes for x in res)
print(json.dumps(dict(V=V, rss_mb=peak_mb(), rss_before_mb=before, table_mb=table / 2**20)))
"""


@section("memory", "Peak memory (fresh subprocesses, summary mode, inputs built per chunk)",
         columns=("V", "chunk", "n_steps", "rss_before_mb", "rss_mb", "table_mb"))
def measure_rss(b: Bench) -> list:
    """Peak RSS (``VmHWM``) of the headline kernel at two variant counts, one chunk of inputs at
    a time (``jaxtvfc.engine.run(params=callable)``)."""
    if not b.P["rss"]:
        b.note("memory", "Skipped in this preset.")
        return []
    rows = []
    for V in b.P["rss"]:
        code = _RSS_SCRIPT.format(V=V, chunk=b.P["rss_chunk"], steps=b.P["rss_steps"])
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
        if r.returncode != 0:
            b.note("memory", f"The run of {V:,} variants failed: {r.stderr.strip()[-300:]}")
            continue
        d = json.loads(r.stdout.strip().splitlines()[-1])
        rows.append(dict(d, chunk=b.P["rss_chunk"], n_steps=b.P["rss_steps"]))
        b.log(f"  peak RSS {V:,} variants: {d['rss_mb']:.0f} MB (table {d['table_mb']:.1f} MB)")
    return rows


_CLI_PEAK = r"""
import sys
from jaxtvfc.cli import main
code = main(sys.argv[1:])
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")][0].split()[1]
print("PEAK", int(hwm) * 1024, code)
"""


def _cli_peak(argv: list, cwd=None, timeout: int = 1800) -> tuple[int, int, float, str]:
    """``jaxtvfc ARGV`` in a fresh process: ``(exit code, peak RSS bytes, wall s, stderr tail)``."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", _CLI_PEAK, *map(str, argv)], capture_output=True, text=True,
                       timeout=timeout, cwd=cwd)
    wall = time.perf_counter() - t0
    line = [x for x in r.stdout.splitlines() if x.startswith("PEAK")]
    if r.returncode != 0 or not line:
        return r.returncode or 1, 0, wall, r.stderr.strip()[-300:]
    _, peak, code = line[-1].split()
    return int(code), int(peak), wall, r.stderr.strip()[-300:]


PROVENANCE = ("started", "finished", "written", "git", "host", "versions", "compilation_cache", "cpu_count",
              "load_avg")
"""Keys of a run's manifest (``run_info.json``) that record when, where and by which commit it ran
rather than what it computed; with every ``*_s`` timing, they are left out when a regenerated
manifest is compared with the committed one (every other key, e.g. the paper's growth fit,
must match)."""


def _manifest_content(path: Path):
    """A manifest without :data:`PROVENANCE` and timings (``*_s``), at every depth (the paper's
    ``groups`` carry their own ``wall_s``)."""
    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in PROVENANCE and not k.endswith("_s")}
        return [strip(v) for v in x] if isinstance(x, list) else x

    return strip(json.loads(path.read_text()))


def _same_file(a: Path, b: Path) -> bool:
    if not a.is_file():
        return False
    if b.name == io.MANIFEST:
        return _manifest_content(a) == _manifest_content(b)
    return a.read_bytes() == b.read_bytes()


def _same_files(a: Path, b: Path) -> tuple[int, list]:
    """``(files compared, names that differ or are missing)`` of every file of ``b`` against ``a``:
    byte for byte, manifests by their content (:data:`PROVENANCE` and timings left out)."""
    names = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    differ = [str(n) for n in names if not _same_file(a / n, b / n)]
    return len(names), differ


def _scale_long_run(b: Bench, tmp: Path) -> list:
    """N = 48 x 20,000 steps: the estimate ``jaxtvfc run`` checked against its own peak."""
    rows = []
    big = tmp / "big.toml"
    big.write_text("[scenario]\nn_agents = 48\nduration = 200.0\nrecord_every = 1\nnoise = false\n"
                   "[metrics]\nwindow = [15.0, 40.0]\n")
    for every in (0, 1):
        out = tmp / f"big{every}"
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "jaxtvfc", "run", str(big), "--record-every", str(every),
                            "--no-plot", "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=1800)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            b.note("scale", f"N = 48 x 20,000 steps, record_every = {every}: failed ({r.stderr.strip()[-300:]})")
            continue
        info = json.loads((out / "run_info.json").read_text())
        est, peak = info["memory_estimate_bytes"] / 2**20, info["peak_rss_bytes"] / 2**20
        rows.append(dict(check=f"n48_steps20000_record{every}", measured=est / peak, unit="estimate / peak",
                         detail=f"estimate {est:.0f} MiB, peak {peak:.0f} MiB", wall_s=wall))
        b.log(f"  N = 48 x 20,000 steps, record_every = {every}: estimate {est:.0f} MiB, peak {peak:.0f} MiB")
    return rows


def _scale_reverse(b: Bench) -> list:
    """Reverse mode over 6,000 steps: XLA's temporary allocation per checkpointing rule."""
    import jax
    import jax.numpy as jnp
    import jax.random as jr

    from jaxtvfc.scenario import build_scenario
    from jaxtvfc.sensitivity import derivatives as S

    doc = dict(scenario=dict(duration=60.0, dt=0.01, mode="cl", record_every=0),
               attack=[dict(agent=2, kind="additive", bias=[0.3, -0.2], t_start=15.0)])
    sc = build_scenario(doc)
    inputs = S.resolve_keys(doc, sc.params, ["gains.kappa_g"])
    th = jnp.asarray([2.0])
    t0 = time.perf_counter()
    temp = {}
    for ck in (None, "step", "nested"):
        def loss(t, ck=ck):
            return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, t), jr.key(0), checkpoint=ck)[0]

        mem = jax.jit(jax.grad(loss)).lower(th).compile().memory_analysis()
        temp[str(ck)] = mem.temp_size_in_bytes if mem is not None else float("nan")
    wall = time.perf_counter() - t0
    b.log(f"  reverse mode, 6,000 steps, temp MiB: { {k: round(v / 2**20, 1) for k, v in temp.items()} }")
    return [dict(check=f"reverse6000_{ck}", measured=v / 2**20, unit="MiB (XLA temp)", detail=f"checkpoint = {ck}",
                 wall_s=wall / 3) for ck, v in temp.items()]


def _scale_cli(b: Bench, tmp: Path) -> list:
    """The 100,000-variant study's dry run, and the full paper against the committed results."""
    rows = []
    code, peak, wall, err = _cli_peak(["sweep", io.sweeps_dir() / "studies" / "grid_100k.toml", "--dry-run",
                                       "--no-time", "--out", tmp / "grid_100k"])
    if code == 0:
        rows.append(dict(check="dry_run_100k", measured=wall, unit="s", detail=f"peak {peak / 2**20:.0f} MiB",
                         wall_s=wall))
        b.log(f"  100,000-variant dry run: {wall:.1f} s, peak {peak / 2**20:.0f} MiB")
    else:
        b.note("scale", f"The 100,000-variant dry run failed (exit {code}): {err}")
    committed = Path(__file__).resolve().parents[1] / "results" / "paper"  # in a checkout only
    code, peak, wall, err = _cli_peak(["paper", "--out", tmp / "paper"], timeout=3600)
    if code != 0:
        b.note("scale", f"The full `jaxtvfc paper` failed (exit {code}): {err}")
    elif committed.is_dir():
        n, differ = _same_files(tmp / "paper", committed)
        rows.append(dict(check="paper_full", measured=len(differ), unit="files differing",
                         detail=f"{n} committed files compared, {io.MANIFEST} without its provenance and timings; "
                                f"peak {peak / 2**20:.0f} MiB"
                         + (f"; differ: {', '.join(differ[:5])}" if differ else ""), wall_s=wall))
        b.log(f"  full paper: {wall:.0f} s, peak {peak / 2**20:.0f} MiB, {len(differ)} of {n} files differ")
    else:
        b.note("scale", f"The full paper ran in {wall:.0f} s (peak {peak / 2**20:.0f} MiB); no committed "
               "results/paper beside this installation to compare with.")
    return rows


@section("scale", "Scale and memory checks (formerly tests; fresh processes)",
         columns=("check", "measured", "unit", "detail", "wall_s"))
def measure_scale(b: Bench) -> list:
    """The checks too large for a test suite on a 2-core machine, each with its criterion among the
    checks: a long recorded run's memory estimate against its peak (N = 48, 20,000 steps, summary
    only and every step recorded), reverse mode's XLA temporary memory over 6,000 steps with and
    without checkpointing, the 100,000-variant study's dry run, and the full ``jaxtvfc paper``
    (wall, peak, and every file byte-identical to the committed ``results/paper``)."""
    if not b.P.get("scale"):
        b.note("scale", "Skipped in this preset (the full preset runs it).")
        return []
    with tempfile.TemporaryDirectory(prefix="jaxtvfc-bench-") as tmp:
        return _scale_long_run(b, Path(tmp)) + _scale_reverse(b) + _scale_cli(b, Path(tmp))
