"""Running sweeps (``jaxtvfc.sweep.run`` and ``jaxtvfc.sweep.store``): nothing lost, nothing mixed.

* every row reproduces ``jaxtvfc.simulate`` of its variant under its stream: common noise
  ``fold_in(key(seed), d)``, independent noise ``fold_in(fold_in(key(seed), d), v)``;
* the table does not depend on the chunk size (both noise modes), the device count (two CPU
  devices in a subprocess) or the executor (a Dask ``LocalCluster`` of two worker processes):
  equal bit for bit;
* SIGKILL mid-sweep, then the same command again: the finished chunks are skipped and the table
  equals an uninterrupted run's; Ctrl-C finishes the chunk in progress, says how to resume and
  exits 130;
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
import textwrap
import time
import tomllib
from pathlib import Path

import jax.random as jr
import numpy as np
import pandas as pd
import pytest

import jaxtvfc
from jaxtvfc import cli
from jaxtvfc.errors import SweepError
from jaxtvfc.scenario import build_scenario
from jaxtvfc.sweep import run, store
from jaxtvfc.sweep.spec import _point_indices, load_spec, plan, variant_document
from tests.helpers import default_sigint, tiny_scenario

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, JAX_PLATFORMS="cpu")

BASE = tiny_scenario(name=None, mode="cl_gain", attack="hybrid")

SPEC = """
[sweep]
base = "base.toml"
seeds = 2
noise = "{noise}"
[[sweep.grid]]
key = "attack[0].bias"
values = [[0.5, 0.5], [2, 2]]
[[sweep.grid]]
key = "gains.kappa_g"
logspace = [0.5, 4.0, 3]
"""
MODES = """
[[sweep.grid]]
key = "scenario.mode"
values = ["none", "cl_gain"]
"""


def _write(folder: Path, noise: str = "common", spec: str = SPEC, base: str = BASE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.toml").write_text(textwrap.dedent(base))
    path = folder / "spec.toml"
    path.write_text(textwrap.dedent(spec.format(noise=noise)))
    return path


@pytest.fixture(scope="module")
def specs(tmp_path_factory):
    """``common``: 2 biases x 3 gains x 2 modes (two structure groups) x 2 draws; ``independent``:
    the same in mode cl_gain only (one group, fewer compiles)."""
    tmp = tmp_path_factory.mktemp("specs")
    return {"common": _write(tmp / "common", "common", SPEC + MODES),
            "independent": _write(tmp / "independent", "independent")}


@pytest.fixture(scope="module")
def reference(specs, tmp_path_factory):
    """The uninterrupted local run of each spec (one chunk per draw and group)."""
    tmp = tmp_path_factory.mktemp("ref")
    return {mode: run.run_sweep(load_spec(p), tmp / mode, chunk_size=1000) for mode, p in specs.items()}


def _same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    pd.testing.assert_frame_equal(a.reset_index(drop=True), b.reset_index(drop=True), check_exact=True)


@pytest.mark.slow  # 39 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("noise", ["common", "independent"])
def test_rows_reproduce_simulate_under_their_streams(specs, reference, noise):
    spec = load_spec(specs[noise])
    table = reference[noise].table
    idx = _point_indices(spec)
    for v in ((0, 5, 11) if noise == "common" else (0, 5)):
        sc = build_scenario(variant_document(spec, tuple(int(i) for i in idx[v])))
        for d in range(spec.seeds):
            key = jr.fold_in(jr.key(spec.seed), d)
            if noise == "independent":
                key = jr.fold_in(key, v)
            s = jaxtvfc.simulate(sc, key, record_every=0).summary
            row = table[(table.variant == v) & (table.draw == d)].iloc[0]
            for m in ("restoration", "min_index", "time_to_recover", "modified_restoration"):
                np.testing.assert_allclose(row[m], float(s._asdict()[m]), rtol=1e-10, atol=1e-12, err_msg=m)
            assert bool(row["recovered"]) == bool(s.recovered) and bool(row["diverged"]) == bool(s.diverged)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_common_noise_gives_variants_the_same_draw(reference):
    """Under common noise, two variants with equal numbers in one draw are equal; draws differ."""
    t = reference["common"].table
    assert t.groupby("draw")["min_index"].nunique().min() > 1
    d0, d1 = (t[t.draw == d].set_index("variant")["min_index"] for d in (0, 1))
    assert not np.array_equal(d0.to_numpy(), d1.to_numpy())


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_table_schema(reference, specs):
    spec = load_spec(specs["common"])
    t = reference["common"].table
    assert list(t.columns[:6]) == ["variant", "draw", "group", "attack[0].bias", "gains.kappa_g", "scenario.mode"]
    assert len(t) == spec.n_variants * spec.seeds == 24
    assert t[["variant", "draw"]].duplicated().sum() == 0
    assert list(t["attack[0].bias"].unique()) == ["[0.5, 0.5]", "[2, 2]"]  # list values: their TOML text
    assert t["gains.kappa_g"].dtype == np.float64 and t["variant"].dtype == np.int64
    for m in ("restoration", "time_to_recover", "min_index", "recovered", "diverged", "detected", "detection_delay"):
        assert m in t.columns
    assert [c for c in t.columns if c.startswith("detected[")] == [f"detected[{i}]" for i in range(1, 7)]
    # Agent 1 is the attacked one: its columns carry the summary columns' values.
    np.testing.assert_array_equal(t["detected"], t["detected[1]"])
    assert not t[[f"detected[{i}]" for i in range(2, 7)]].to_numpy().any()
    assert t.loc[~t["detected"], "detection_delay"].isna().all()
    assert (t.group == (t["scenario.mode"] == "cl_gain")).all()


@pytest.mark.slow  # 22 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("noise,chunk", [("common", 2), ("independent", 5)])
def test_table_does_not_depend_on_chunk_size(specs, reference, tmp_path, noise, chunk):
    res = run.run_sweep(load_spec(specs[noise]), tmp_path / "out", chunk_size=chunk)
    assert res.n_chunks > reference[noise].n_chunks
    _same(res.table, reference[noise].table)


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_run_directory_files(specs, reference):
    out = Path(reference["common"].out)
    spec = load_spec(specs["common"])
    assert (out / "spec.toml").read_text() == specs["common"].read_text()
    resolved = load_spec(out / "resolved.toml")
    assert resolved.digest() == spec.digest() and resolved.n_variants == spec.n_variants
    m = json.loads((out / "manifest.json").read_text())
    assert m["spec_hash"] == spec.digest() and m["precision"] == "float64"
    assert {"jaxtvfc", "jax", "jaxlib", "numpy", "python"} <= set(m["versions"]) and "git" in m and "host" in m
    assert m["format"] == 1 and m["command"] == "sweep"  # the manifest core of jaxtvfc.io.new_manifest
    assert m["started"] and m["finished"] and m["sessions"][-1]["status"] == "complete"
    assert [g["mode"] for g in m["groups"]] == ["none", "cl_gain"]
    assert sorted(p.name for p in (out / "chunks").iterdir()) == [f"chunk-{i:06d}.parquet" for i in range(len(m["chunks"]))]
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp")]
    _same(pd.read_parquet(out / "table.parquet"), reference["common"].table)
    assert {a["field"]: a["scale"] for a in m["axes"]}["sweep.grid[1]"] == "log"


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_rerun_skips_finished_chunks(specs, reference):
    out = reference["common"].out
    res = run.run_sweep(load_spec(specs["common"]), out)
    assert res.ran == 0 and res.skipped == res.n_chunks
    _same(res.table, reference["common"].table)


@pytest.mark.slow  # 3 s in the measured default run: out of the few-minute suite
def test_changed_spec_or_precision_is_refused_and_force_starts_over(specs, tmp_path):
    folder = specs["common"].parent
    out = tmp_path / "out"
    run.run_sweep(load_spec(specs["common"]), out, chunk_size=1000)
    changed = folder / "changed.toml"
    changed.write_text(specs["common"].read_text().replace("seeds = 2", "seeds = 1"))
    with pytest.raises(SweepError, match="another sweep") as info:
        run.run_sweep(load_spec(changed), out)
    assert info.value.field == "--out"
    with pytest.raises(SweepError, match="chunk size"):
        run.run_sweep(load_spec(specs["common"]), out, chunk_size=3)
    manifest = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps(dict(manifest, precision="float32")))
    with pytest.raises(SweepError, match="float32"):
        run.run_sweep(load_spec(specs["common"]), out)
    res = run.run_sweep(load_spec(changed), out, force=True)
    assert res.ran == res.n_chunks and len(res.table) == 12 and res.table.draw.max() == 0
    assert json.loads((out / "manifest.json").read_text())["spec_hash"] == load_spec(changed).digest()


@pytest.mark.slow  # 0 s in the measured default run: out of the few-minute suite
def test_a_folder_that_is_not_a_sweep_is_refused(specs, tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(SweepError, match="not empty"):
        run.run_sweep(load_spec(specs["common"]), tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "mine"


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_stop_event_then_resume(specs, reference, tmp_path):
    """A run stopped between chunks keeps its chunk files; the rerun completes the same table."""
    spec = load_spec(specs["independent"])
    with pytest.raises(run.Interrupted) as info:
        run.run_sweep(spec, tmp_path, chunk_size=5, max_chunks=2)
    assert info.value.done == 2 and info.value.total == 3
    m = json.loads((tmp_path / "manifest.json").read_text())
    assert m["sessions"][-1]["status"] == "interrupted" and m["finished"] is None
    assert not (tmp_path / "table.parquet").exists()
    res = run.run_sweep(spec, tmp_path)
    assert (res.ran, res.skipped) == (1, 2)
    _same(res.table, reference["independent"].table)


def _cli(args, **kw):
    return subprocess.Popen([sys.executable, "-m", "jaxtvfc", *map(str, args)], cwd=REPO, env=kw.pop("env", ENV),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_sigint, **kw)


def _wait_for_chunk(proc, out: Path, timeout: float = 240.0) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        n = len(list((out / "chunks").glob("chunk-*.parquet"))) if (out / "chunks").is_dir() else 0
        if n:
            return n
        if proc.poll() is not None:
            raise AssertionError(f"the sweep ended (exit {proc.returncode}) before a chunk was written:\n"
                                 + proc.stderr.read())
        time.sleep(0.01)
    proc.kill()
    raise AssertionError("no chunk file within the timeout")


LONG = """
[sweep]
base = "base.toml"
[[sweep.grid]]
key = "gains.kappa_g"
linspace = [0.5, 3.0, 40]
"""


@pytest.fixture(scope="module")
def long_spec(tmp_path_factory):
    """40 variants of 3 s, one chunk each: long enough to be caught mid-run."""
    folder = tmp_path_factory.mktemp("long")
    path = _write(folder, spec=LONG, base=BASE.replace("duration = 1.0", "duration = 3.0"))
    ref = run.run_sweep(load_spec(path), folder / "ref", chunk_size=1)  # the resumes' chunk size: one compile
    return path, ref.table


@pytest.mark.slow  # the kill/resume matrix: real processes, signals
def test_sigkill_mid_sweep_then_resume_equals_an_uninterrupted_run(long_spec, tmp_path):
    path, ref = long_spec
    out = tmp_path / "out"
    proc = _cli(["sweep", path, "--out", out, "--chunk-size", 1, "--quiet"])
    _wait_for_chunk(proc, out)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stdout.close()
    proc.stderr.close()
    done = len(list((out / "chunks").glob("chunk-*.parquet")))
    assert 0 < done < 40, done
    assert not (out / "table.parquet").exists()
    res = run.run_sweep(load_spec(path), out)  # the same spec: the chunk size comes from the manifest
    assert res.skipped == done and res.ran == 40 - done
    _same(res.table, ref)
    assert not [p for p in out.rglob(".*") if p.name.endswith(".tmp")]


@pytest.mark.slow
def test_ctrl_c_finishes_the_chunk_says_how_to_resume_and_exits_130(long_spec, tmp_path):
    path, ref = long_spec
    out = tmp_path / "out"
    proc = _cli(["sweep", path, "--out", out, "--chunk-size", 1, "--quiet"])
    _wait_for_chunk(proc, out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Resume with: jaxtvfc sweep" in err and "--out" in err, err
    m = json.loads((out / "manifest.json").read_text())
    assert m["sessions"][-1]["status"] == "interrupted"
    res = run.run_sweep(load_spec(path), out)
    assert res.skipped > 0
    _same(res.table, ref)


@pytest.mark.slow  # 18 s in the measured default run: out of the few-minute suite
def test_two_devices_give_the_same_table(specs, reference, tmp_path):
    out = tmp_path / "out"
    env = dict(ENV, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = _cli(["sweep", specs["independent"], "--out", out, "--devices", "all", "--chunk-size", 3, "--quiet"],
                env=env)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    m = json.loads((out / "manifest.json").read_text())
    assert m["sessions"][-1]["devices"] == 2
    _same(pd.read_parquet(out / "table.parquet"), reference["independent"].table)


@pytest.mark.slow  # two worker processes, each importing JAX and compiling the group
def test_dask_local_cluster_gives_the_same_table(specs, reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=":0",
                                  worker_dashboard_address=":0") as cluster:
        res = run.run_sweep(load_spec(specs["independent"]), tmp_path / "out", chunk_size=4, executor="dask",
                            scheduler=cluster.scheduler_address)
    assert res.ran == res.n_chunks == 3
    _same(res.table, reference["independent"].table)
    m = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert m["sessions"][-1]["executor"] == "dask"


# --- pieces -----------------------------------------------------------------------------------------


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_chunk_plan_rows_and_draw_boundaries(specs):
    for noise in ("common", "independent"):
        pl = plan(load_spec(specs[noise]))
        chunks = run.chunk_plan(pl, 4)
        for g in pl.groups:
            mine = [c for c in chunks if c["group"] == g.index]
            covered = np.concatenate([np.arange(c["start"], c["stop"]) for c in mine])
            np.testing.assert_array_equal(covered, np.arange(g.size * pl.spec.seeds))  # every row once
            assert all(c["stop"] - c["start"] <= c["size"] == 4 for c in mine)
            if noise == "common":  # a chunk never spans two draws (one noise key per call)
                assert all(c["start"] // g.size == (c["stop"] - 1) // g.size for c in mine)
        assert [c["index"] for c in chunks] == list(range(len(chunks)))


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_chunk_size_from_the_memory_budget(specs):
    pl = plan(load_spec(specs["common"]))
    assert run.choose_chunk_size(pl, 64 * 2**30) == run.MAX_CHUNK
    # Independent noise: the twin is per variant, two closed loops per variant.
    ind = plan(load_spec(specs["independent"]))
    assert any(g.config.reference_twin for g in ind.groups)
    assert run.choose_chunk_size(ind, 64 * 2**30) == run.max_chunk(ind) == run.MAX_CHUNK // 2
    fixed = run.estimate_memory(pl, 0)
    small = run.choose_chunk_size(pl, fixed + 10 * (run.estimate_memory(pl, 1) - fixed) * 3)
    assert 1 <= small < run.MAX_CHUNK
    assert run.estimate_memory(pl, 100, 2) > run.estimate_memory(pl, 100, 1)
    with pytest.raises(SweepError, match="too little") as info:
        run.choose_chunk_size(pl, 2**20)
    assert info.value.field == "--memory"


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
@pytest.mark.parametrize("text", ["four", "4 parsecs", "-1G", "0", "1KiB"])
def test_sweep_memory_flag_refuses(text, specs, capsys):
    # The one --memory grammar (jaxtvfc.resources.parse_size), through the sweep command.
    assert cli.main(["sweep", str(specs["common"]), f"--memory={text}", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ERROR: --memory: must be") and "Traceback" not in err, err


@pytest.mark.slow  # 1 s in the measured default run: out of the few-minute suite
def test_dry_run_reports_the_plan(specs):
    text = run.dry_run(load_spec(specs["common"]), chunk_size=4, measure=False)
    for phrase in ("12 x 2 draw(s) = 24 runs", "structure groups: 2", "cl_gain", "chunks: 8 of at most 4 runs",
                   "memory: ~", "attack_bias, kappa_g"):
        assert phrase in text, text
    # Under common noise a chunk holds one draw of one group: 6 rows, here in chunks of 4 and 2
    # padded to 4, so 32 rows are computed for 24; the time estimate counts what is computed.
    spec = load_spec(specs["common"])
    (per_row,) = {g.config.n_agents * g.config.n_steps for g in plan(spec).groups}
    assert f"work: {24 * per_row:.3g} agent-steps ({32 * per_row:.3g} computed" in text, text
    assert "computed" not in run.dry_run(spec, chunk_size=6, measure=False)  # nothing padded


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


@pytest.mark.slow  # 6 s in the measured default run: out of the few-minute suite
def test_resolved_toml_of_real_specs_round_trips():
    # The studies with few checked points (each grid point is built when a spec loads).
    for name in ("grid_100k", "strength_x_gain", "unstable_map", "detector_chi"):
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
