"""Running sweeps (``jaxtvfc.sweep.run`` and ``jaxtvfc.sweep.store``): nothing lost, nothing mixed.

The specs are the suite's one sweep (``tests.test_sweep_cli.SPEC``: 12 variants x 2 draws of BASE),
alone and with a ``scenario.mode`` axis (none, cl_gain: two structure groups, two compiled kernels):

* every row of mode none reproduces ``jaxtvfc.simulate`` of its variant under its stream: common
  noise ``fold_in(key(seed), d)``, independent noise ``fold_in(fold_in(key(seed), d), v)``; every
  row of the cl_gain group is the batch engine's run of its variant;
* a real ``jaxtvfc sweep`` process on two devices (each chunk sharded: 6 runs per device) killed
  with SIGKILL mid-sweep, then resumed here on one device (12 runs per call): the finished chunk
  is skipped and the table equals the uninterrupted run's, bit for bit; a run stopped between
  chunks resumes the same way; Ctrl-C finishes the chunk in progress, says how to resume and
  exits 130 (slow); a Dask ``LocalCluster`` of two worker processes gives the same table (slow);
  the chunk plan at another chunk size (host-side: rows, draws, padding). That a run's numbers do
  not depend on the chunk size or its padding: ``tests/test_batch.py`` (the engine's kernels);
* a changed spec (hash) or precision is refused, ``--force`` starts over; a non-empty folder
  that is not a sweep is refused;
* the run directory's files: ``spec.toml`` as given, ``resolved.toml`` (loads as a spec with the
  same hash), the manifest, one chunk file per chunk, no temporaries;
* chunk plans, memory budgets, the TOML emitter and atomic writes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import jax
import jax.random as jr
import numpy as np
import pandas as pd
import pytest

import jaxtvfc
from jaxtvfc import cli
from jaxtvfc.errors import SweepError
from jaxtvfc.noise import draw_key
from jaxtvfc.scenario import build_scenario
from jaxtvfc.sweep import pipeline, run, store
from jaxtvfc.sweep import load_spec, plan, variant_document
from jaxtvfc.sweep.variants import point_indices as _point_indices
from tests.helpers import default_sigint
from tests.test_session import crash_mid_write, sigint_mid_chunk, sigint_to_main  # noqa: F401  (a fixture)
from tests.test_sweep_cli import SPEC, write_sweep

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")

MODES = """
[[sweep.grid]]
key = "scenario.mode"
values = ["none", "cl_gain"]
[sweep.set]
"tuning.t_tune" = 0.3
"""  # cl_gain tunes its gain from 0.3 s (the default 10 s is after the end of the run)
METRICS = ("restoration", "restoration_window", "modified_restoration", "time_to_recover", "min_index",
           "false_alarm_rate")


@pytest.fixture(scope="module")
def specs(tmp_path_factory):
    """``plain``: the suite's sweep (one group); ``modes``: with the mode axis (24 variants, two
    groups); ``independent``: the suite's sweep under independent noise."""
    tmp = tmp_path_factory.mktemp("specs")
    return {"plain": write_sweep(tmp / "plain"), "modes": write_sweep(tmp / "modes", SPEC + MODES),
            "independent": write_sweep(tmp / "independent", SPEC.replace("seeds = 2", 'seeds = 2\nnoise = "independent"'))}


@pytest.fixture(scope="module")
def reference(specs, tmp_path_factory):
    """The uninterrupted local run of each spec (one chunk per draw and group, or per group)."""
    tmp = tmp_path_factory.mktemp("ref")
    return {name: run.run_sweep(load_spec(p), tmp / name) for name, p in specs.items()}


def _same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_exact=True)


def _assert_row(row, s, what: str) -> None:
    for m in METRICS:
        np.testing.assert_allclose(row[m], float(np.asarray(getattr(s, m))), rtol=1e-10, atol=1e-12, err_msg=f"{m} {what}")
    assert (row["recovered"], row["diverged"]) == (bool(s.recovered), bool(s.diverged)), what
    np.testing.assert_array_equal(row[[f"detected[{i}]" for i in range(1, 7)]].to_numpy(bool), s.detected, err_msg=what)


@pytest.mark.parametrize("name", ["modes", "independent"])
def test_rows_reproduce_simulate_under_their_streams(specs, reference, name):
    """Every row of mode none (both noise modes) is ``jaxtvfc.simulate`` of its variant under its
    stream; every row of the cl_gain group is the batch engine's run of that variant (the group's
    compiled kernel: the rows land where they belong; that the engine's kernel reproduces
    ``simulate`` in every mode is ``tests/test_batch.py``'s)."""
    from jaxtvfc import engine

    spec = load_spec(specs[name])
    table = reference[name].table.set_index(["variant", "draw"])
    idx = _point_indices(spec)
    modes = []
    for v in range(spec.n_variants):
        sc = build_scenario(variant_document(spec, tuple(int(i) for i in idx[v])))
        modes.append(sc.config.mode.value)
        if modes[-1] != "none":
            continue
        for d in range(spec.seeds):
            key = draw_key(jr.key(spec.seed), d, v if spec.noise == "independent" else 0)
            _assert_row(table.loc[(v, d)], jax.device_get(jaxtvfc.simulate(sc, key, record_every=0).summary), f"{v} {d}")
    assert modes == (["none", "cl_gain"] * 12 if name == "modes" else ["none"] * 12)  # the last axis varies fastest
    for g in plan(spec).groups:
        if g.config.mode.value == "none":
            continue
        params = g.params._make(np.asarray(x) if n in g.varying else np.broadcast_to(np.asarray(x), (g.size,) + np.shape(x))
                                for n, x in zip(g.params._fields, g.params))
        for d in range(spec.seeds):
            s = engine.run(g.config, params, jr.fold_in(jr.key(spec.seed), d), noise="common", vary=g.varying).summary
            for b, v in enumerate(g.variants):
                _assert_row(table.loc[(int(v), d)], jax.tree_util.tree_map(lambda x, b=b: x[b], s), f"{v} {d}")


def test_table_schema(reference, specs):
    spec = load_spec(specs["modes"])
    t = reference["modes"].table
    assert list(t.columns[:7]) == ["variant", "draw", "group", "attack[0].bias", "gains.kappa_g", "gains.kappa_f",
                                   "scenario.mode"]
    assert len(t) == spec.n_variants * spec.seeds == 48
    assert t[["variant", "draw"]].duplicated().sum() == 0
    assert list(t["attack[0].bias"].unique()) == ["[0.5, 0.5]", "[2, 2]"]  # list values: their TOML text
    assert t["gains.kappa_g"].dtype == np.float64 and t["variant"].dtype == np.int64
    assert list(t.columns[7:15]) == ["restoration", "restoration_window", "modified_restoration", "time_to_recover",
                                     "min_index", "false_alarm_rate", "recovered", "diverged"]
    assert [c for c in t.columns if c.startswith("detected[")] == [f"detected[{i}]" for i in range(1, 7)]
    # Agent 1 is the attacked one: its columns carry the summary columns' values.
    np.testing.assert_array_equal(t["detected"], t["detected[1]"])
    np.testing.assert_array_equal(t["detection_delay"].fillna(-1), t["detection_delay[1]"].fillna(-1))
    assert not t[[f"detected[{i}]" for i in range(2, 7)]].to_numpy().any()
    assert t.loc[~t["detected"], "detection_delay"].isna().all()
    np.testing.assert_array_equal(t.group, t["scenario.mode"] == "cl_gain")


def test_run_directory_files(specs, reference):
    out = Path(reference["modes"].out)
    spec = load_spec(specs["modes"])
    assert (out / "spec.toml").read_text() == specs["modes"].read_text()
    resolved = load_spec(out / "resolved.toml")
    assert resolved.digest() == spec.digest() and resolved.n_variants == spec.n_variants
    m = json.loads((out / "manifest.json").read_text())
    assert m["spec_hash"] == spec.digest() and m["precision"] == "float64"
    assert set(m["versions"]) == {"jaxtvfc", "jax", "jaxlib", "numpy", "python"}
    assert m["versions"]["jax"] == jax.__version__ and m["versions"]["jaxtvfc"] == jaxtvfc.__version__
    assert m["format"] == 1 and m["command"] == "sweep"  # the manifest core of jaxtvfc.io.new_manifest
    assert m["started"] <= m["finished"] and [s["status"] for s in m["sessions"]] == ["complete"]
    assert [(g["mode"], g["size"]) for g in m["groups"]] == [("none", 12), ("cl_gain", 12)]
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [f"chunk-{i:06d}.parquet" for i in range(4)]
    assert len(m["chunks"]) == 4  # a chunk per draw and group
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp")]
    _same(pd.read_parquet(out / "table.parquet"), reference["modes"].table)
    assert [a["scale"] for a in m["axes"]] == ["category", "log", "linear", "category"]


def test_rerun_skips_finished_chunks(specs, reference):
    res = run.run_sweep(load_spec(specs["modes"]), reference["modes"].out)
    assert (res.ran, res.skipped) == (0, 4)
    _same(res.table, reference["modes"].table)


def test_changed_spec_or_precision_is_refused_and_force_starts_over(specs, reference, tmp_path):
    out = tmp_path / "out"
    run.run_sweep(load_spec(specs["plain"]), out)
    changed = specs["plain"].parent / "changed.toml"
    changed.write_text(specs["plain"].read_text().replace("seeds = 2", "seeds = 1"))
    with pytest.raises(SweepError, match="another sweep") as info:
        run.run_sweep(load_spec(changed), out)
    assert info.value.field == "--out"
    with pytest.raises(SweepError, match="chunk size"):
        run.run_sweep(load_spec(specs["plain"]), out, chunk_size=3)
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps(dict(manifest, precision="float32")))
    with pytest.raises(SweepError, match="float32"):
        run.run_sweep(load_spec(specs["plain"]), out)
    res = run.run_sweep(load_spec(changed), out, force=True)
    assert res.ran == res.n_chunks == 1 and res.table.draw.max() == 0
    _same(res.table, reference["plain"].table[reference["plain"].table.draw == 0])  # draw 0 is draw 0
    assert json.loads((out / "manifest.json").read_text())["spec_hash"] == load_spec(changed).digest()


def test_a_folder_that_is_not_a_sweep_is_refused(specs, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SweepError, match="not empty"):
        run.run_sweep(load_spec(specs["plain"]), tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["notes.txt"] and (tmp_path / "notes.txt").read_text() == "mine"


def test_stop_event_then_resume(specs, reference, tmp_path):
    """A run stopped between chunks keeps its chunk files; the rerun completes the same table."""
    spec = load_spec(specs["plain"])
    with pytest.raises(run.Interrupted) as info:
        run.run_sweep(spec, tmp_path, max_chunks=1)
    assert (info.value.done, info.value.total) == (1, 2)
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert [s["status"] for s in m["sessions"]] == ["interrupted"] and m["finished"] is None
    assert not (tmp_path / "table.parquet").exists()
    res = run.run_sweep(spec, tmp_path)
    assert (res.ran, res.skipped, res.chunk_sizes) == (1, 1, (12,))
    _same(res.table, reference["plain"].table)


@pytest.mark.usefixtures("sigint_to_main")
def test_sigint_mid_chunk_then_resume_is_byte_identical(specs, reference, tmp_path, monkeypatch):
    """The session's interrupt rule under a real SIGINT (tests/test_session.py)."""
    sigint_mid_chunk(lambda out: run.run_sweep(load_spec(specs["plain"]), out), pipeline, "run_chunk", 2,
                     reference["plain"].out, tmp_path / "out", monkeypatch)


def test_a_crash_mid_write_loses_nothing(specs, reference, tmp_path, monkeypatch):
    """A full disk while a chunk file is written, a torn file, a killed writer's temporary (tests/test_session.py)."""
    crash_mid_write(lambda out: run.run_sweep(load_spec(specs["plain"]), out), 2, reference["plain"].out,
                    tmp_path / "out", monkeypatch)


# --- real processes, real signals ---------------------------------------------------------------------

# ``jaxtvfc sweep`` whose every chunk first waits 0.4 s, so that the test's signal lands mid-sweep
# whatever the machine's load (the pause is the only difference to the console script).
_PAUSED_SWEEP = """
import sys, time
import jaxtvfc.sweep.pipeline as pipeline
run_chunk = pipeline.run_chunk
pipeline.run_chunk = lambda *a, **k: time.sleep(0.4) or run_chunk(*a, **k)
from jaxtvfc.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _paused_sweep(args, **kw):
    env = dict(ENV, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    return subprocess.Popen([sys.executable, "-c", _PAUSED_SWEEP, "sweep", *map(str, args)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint, **kw)


def _wait_for_chunk(proc, out: Path, timeout: float = 240.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if (out / "chunks").is_dir() and any((out / "chunks").glob("chunk-*.parquet")):
            return
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended (exit {proc.returncode}) before a chunk was written:\n"
                                 + proc.stderr.read())
        time.sleep(0.01)
    proc.kill()
    raise AssertionError("no chunk file within the timeout")


def test_sigkill_mid_sweep_on_two_devices_then_resume_on_one(specs, reference, tmp_path):
    out = tmp_path / "out"
    proc = _paused_sweep([specs["plain"], "--out", out, "--devices", "all", "--quiet"])
    _wait_for_chunk(proc, out)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    done = len(list((out / "chunks").glob("chunk-*.parquet")))
    assert done == 1, done  # the second chunk was waiting its 0.4 s
    assert not (out / "table.parquet").exists()
    killed = json.loads((out / "manifest.json").read_text())["sessions"]
    assert [(s["status"], s["devices"]) for s in killed] == [("running", 2)]  # killed: never closed
    res = run.run_sweep(load_spec(specs["plain"]), out)  # the same spec: the chunk size comes from the manifest
    assert (res.skipped, res.ran) == (1, 1)
    _same(res.table, reference["plain"].table)
    assert [s["status"] for s in json.loads((out / "manifest.json").read_text())["sessions"]] == ["running", "complete"]
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp")]


@pytest.mark.slow  # a real process under Ctrl-C
def test_ctrl_c_finishes_the_chunk_says_how_to_resume_and_exits_130(tmp_path):
    spec = write_sweep(tmp_path / "four", SPEC.replace("seeds = 2", "seeds = 4"))  # 4 chunks: one per draw
    ref = run.run_sweep(load_spec(spec), tmp_path / "ref").table
    out = tmp_path / "out"
    proc = _paused_sweep([spec, "--out", out, "--quiet"])
    _wait_for_chunk(proc, out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Resume with: jaxtvfc sweep" in err and "--out" in err, err
    m = json.loads((out / "manifest.json").read_text())
    assert m["sessions"][-1]["status"] == "interrupted"
    done = m["sessions"][-1]["ran"]
    assert 1 <= done < 4 and len(list((out / "chunks").glob("chunk-*.parquet"))) == done
    res = run.run_sweep(load_spec(spec), out)
    assert (res.skipped, res.ran) == (done, 4 - done)
    _same(res.table, ref)


@pytest.mark.slow  # two worker processes, each importing JAX and compiling the group
def test_dask_local_cluster_gives_the_same_table(specs, reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                                  worker_dashboard_address=":0") as cluster:
        res = run.run_sweep(load_spec(specs["independent"]), tmp_path / "out", chunk_size=10, executor="dask",
                            scheduler=cluster.scheduler_address)
    assert res.ran == res.n_chunks == 3
    _same(res.table, reference["independent"].table)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert m["sessions"][-1]["executor"] == "dask"


# --- pieces -----------------------------------------------------------------------------------------


def test_chunk_plan_rows_and_draw_boundaries(specs):
    for name in ("modes", "independent"):
        pl = plan(load_spec(specs[name]))
        chunks = run.chunk_plan(pl, 5)
        for g in pl.groups:
            mine = [c for c in chunks if c["group"] == g.index]
            covered = np.concatenate([np.arange(c["start"], c["stop"]) for c in mine])
            np.testing.assert_array_equal(covered, np.arange(g.size * pl.spec.seeds))  # every row once
            assert all(c["stop"] - c["start"] <= c["size"] == 5 for c in mine)
            if name == "modes":  # common noise: a chunk never spans two draws (one noise key per call)
                assert all(c["start"] // g.size == (c["stop"] - 1) // g.size for c in mine)
        assert [c["index"] for c in chunks] == list(range(len(chunks)))
        assert len(chunks) == (12 if name == "modes" else 5)  # 2 groups x 2 draws x (5, 5, 2); 24 rows in 5s


def test_chunk_size_from_the_memory_budget(specs):
    pl = plan(load_spec(specs["modes"]))
    assert run.choose_chunk_size(pl, 64 * 2**30) == run.MAX_CHUNK
    # Independent noise: the twin is per variant, two closed loops per variant: its own cap.
    ind = plan(load_spec(specs["independent"]))
    assert any(g.config.reference_twin for g in ind.groups)
    assert run.choose_chunk_size(ind, 64 * 2**30) == run.max_chunk(ind) == run.TWIN_CHUNK < run.MAX_CHUNK
    fixed = run.estimate_memory(pl, 0)
    per_row = run.estimate_memory(pl, 1) - fixed
    small = run.choose_chunk_size(pl, fixed + 30 * per_row)
    assert 1 <= small < run.MAX_CHUNK and run.estimate_memory(pl, small) <= fixed + 30 * per_row
    assert run.estimate_memory(pl, 100, 2) > run.estimate_memory(pl, 100, 1)
    with pytest.raises(SweepError, match="too little") as info:
        run.choose_chunk_size(pl, 2**20)
    assert info.value.field == "--memory"


@pytest.mark.parametrize("text", ["four", "4 parsecs", "-1G", "0", "1KiB"])
def test_sweep_memory_flag_refuses(text, specs, capsys):
    # The one --memory grammar (jaxtvfc.resources.parse_size), through the sweep command.
    assert cli.main(["sweep", str(specs["plain"]), f"--memory={text}", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --memory: must be") and "Traceback" not in err, err


def test_dry_run_reports_the_plan(specs):
    spec = load_spec(specs["modes"])
    text = run.dry_run(spec, chunk_size=4, measure=False)
    for phrase in ("24 x 2 draw(s) = 48 runs", "structure groups: 2", "cl_gain", "chunks: 12 of at most 4 runs",
                   "memory: ~", "attack_bias, kappa_f, kappa_g, kappa_g_max"):
        assert phrase in text, text
    # Under common noise a chunk holds one draw of one group: 12 rows, in chunks of 4.
    (per_row,) = {g.config.n_agents * g.config.n_steps for g in plan(spec).groups}
    assert f"work: {48 * per_row:.3g} agent-steps\n" in text + "\n", text
    # In chunks of 5 (5, 5, 2 padded to 5) 60 rows are computed for 48: the time estimate counts them.
    assert f"work: {48 * per_row:.3g} agent-steps ({60 * per_row:.3g} computed" in run.dry_run(
        spec, chunk_size=5, measure=False)


TOML_DOCS = [
    {"a": 1, "b": 2.5, "c": "x \"q\" \\ \n", "d": [1, 2.0, -3e-12], "e": True, "f": float("inf")},
    {"sweep": {"name": "n", "set": {"attack[0].bias": [1.0, 1.0], "gains.kappa_g": 0.5}, "grid": [
        {"key": "gains.kappa_g", "values": [0.5, 1.0]}, {"key": "attack[0].bias", "values": [[1, 1], [2, 2]]}],
        "zip": [], "random": {"n": 4, "attack[0].c_a": {"uniform": [0.0, 1.5]}}},
     "base": {"scenario": {"duration": 1.0, "mode": "cl"}, "attack": [{"agent": 1, "kind": "additive"}],
              "formation": {"keyframes": [{"shape": "hexagon", "reach": 0.0}, {"shape": "line", "reach": 2.0}]}}},
    {"empty": {}, "deep": {"x": {"y": {"z": [{"k": 1}]}}}, "list_of_lists": [[1, 2], [3]]},
]


@pytest.mark.parametrize("doc", TOML_DOCS)
def test_toml_writer_round_trips(doc):
    assert tomllib.loads(store.toml_dumps(doc)) == doc


def test_resolved_toml_of_real_specs_round_trips():
    # A random axis of 100,000 draws and a grid over the detector (each grid point is built when a spec loads).
    for name in ("grid_100k", "detector_chi"):
        path = REPO / "sweeps" / "studies" / f"{name}.toml"
        resolved = store._plain(load_spec(path).resolved())
        assert tomllib.loads(store.toml_dumps(resolved)) == resolved, path


def test_atomic_write_leaves_the_old_file_on_failure(tmp_path):
    from jaxtvfc import io

    target = tmp_path / "f.txt"
    io.atomic_write_text(target, "old")
    with pytest.raises(RuntimeError):
        with io.atomic_open(target, "w") as f:
            f.write("new, half")
            raise RuntimeError("crash")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]
    # Ordinary permissions (0o666 less the umask), like any file the process creates.
    mask = os.umask(0)
    os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~mask


def test_key_column_types():
    assert store.key_column([1, 2]).dtype == np.int64
    assert store.key_column([1, 2.5]).dtype == np.float64
    assert store.key_column([True, False]).dtype == bool
    assert list(store.key_column([[1, 2], [0.5, 0.5]])) == ["[1, 2]", "[0.5, 0.5]"]
    assert list(store.key_column(["cl", "none"])) == ["cl", "none"]


def test_final_line_names_the_real_chunk_sizes(specs):
    """What a sweep's final line says ("chunks of 2 and 5 runs"): the plan's real row counts."""
    assert run.chunk_sizes(run.chunk_plan(plan(load_spec(specs["plain"])), 5)) == (2, 5)
    assert run.describe_chunk_sizes([2, 5]) == "2 and 5 runs"
    assert run.describe_chunk_sizes([4096]) == "4,096 runs" and run.describe_chunk_sizes([1]) == "1 run"
    assert run.describe_chunk_sizes([1, 2, 3, 4, 5]) == "1, ... and 5 runs"
