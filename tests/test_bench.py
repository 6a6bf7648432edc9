"""``jaxtvfc bench``: a tiny in-process run through the sweep path, and its host-side parts."""

import csv
import json
import types

import jax
import numpy as np
import pytest

from jaxtvfc.analysis import bench
from jaxtvfc.resources import ResourceError

# A stand-in for ../shared/perf/proto_jax.py: prints a noise line, then the prototype's JSON line
# (a rate that depends on the precision and the device count, so the ratios can be checked).
FAKE_YARDSTICK = r"""
import json, sys
a = sys.argv[1:]
x64, dev = "--x64" in a, int(a[a.index("--devices") + 1]) if "--devices" in a else 1
assert a[:8] == ["--impl", "soa", "--filt", "scalar", "--layout", "tuple", "--rng", "crn"], a
print("compiling ...")
print(json.dumps(dict(B=int(a[a.index("--B") + 1]), T=int(a[a.index("--T") + 1]), compile_s=0.5,
                      agent_steps_per_s=(2e5 if x64 else 4e5) * dev, clean=True)))
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    script = out / "proto_jax.py"
    script.write_text(FAKE_YARDSTICK)
    lines: list = []
    data = bench.run(out, "tiny", log=lines.append, yardstick=script)
    return out, data


@pytest.mark.slow  # the whole bench end to end (tiny preset); the README's `bench --quick` runs in the slow suite too
def test_tiny_bench_writes_report(tiny):
    out, data = tiny
    for name in ("REPORT.md", "throughput.csv", "run_info.json"):
        assert (out / name).stat().st_size > 0, name
    with open(out / "throughput.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {"headline", "numpy", "yardstick"} <= {r["section"] for r in rows}
    thr = np.array([float(r["agent_steps_per_s"]) for r in rows if r["agent_steps_per_s"]])
    assert np.all(np.isfinite(thr)) and np.all(thr > 0)
    # The headline ran through the sweep path in both precisions, full-length runs, with the paper's
    # three metrics, the study's list and every metric side by side.
    head = data["rows"]["headline"]
    assert {(r["dtype"], r["metrics"]) for r in head} == {(d, m) for d in ("float64", "float32")
                                                          for m in bench.METRIC_LISTS}
    n_metrics = {r["metrics"]: r["n_metrics"] for r in head}
    assert n_metrics["paper"] == 3 and n_metrics["study"] < n_metrics["every"]
    for r in head:
        assert r["mode"] == bench.HEADLINE_MODE and r["N"] == 6 and r["n_steps"] == 6000
        assert r["B"] == 4  # 2 x 2 points of the shipped axes
        assert r["compile_s"] >= 0 and r["variants_per_s"] == pytest.approx(r["agent_steps_per_s"] / (6 * 6000))
        assert r["rate_from"] == "draw(s) 1"  # draw 0 compiled; the rate is the warm draw's
    # The first list of each precision compiles; the others compile only where their kernel differs.
    assert all(r["compile_s"] > 0 for r in head if r["metrics"] == "paper")
    # The batched NumPy comparator agrees with the kernel on the same noise.
    assert [r["case"] for r in data["rows"]["numpy"]] == ["numpy_batched"]
    for r in data["rows"]["numpy"]:
        assert r["max_abs_diff_vs_kernel"] < 1e-10, r
    json.loads((out / "run_info.json").read_text())


@pytest.mark.slow
def test_tiny_bench_ratios_and_targets_are_computed(tiny):
    out, data = tiny
    yard = {(r["dtype"], r["devices"]): r for r in data["rows"]["yardstick"]}
    assert yard[("float32", 1)]["agent_steps_per_s"] == 4e5 and yard[("float64", 1)]["agent_steps_per_s"] == 2e5
    most = max(r["devices"] for r in data["rows"]["headline"])
    paper = {r["dtype"]: r for r in data["rows"]["headline"] if r["metrics"] == "paper" and r["devices"] == most}
    tables = [paper[d]["agent_steps_per_s"] / yard[(d, most)]["agent_steps_per_s"] for d in ("float32", "float64")]
    assert yard[("float64", most)]["headline_over_this"] == pytest.approx(tables[1])
    # The paired rounds: per dtype, the preset's rounds, headline and yardstick in turn (the order
    # reversed every other round), each round's ratio its own two rates'; the target is their median.
    pairs = data["rows"]["pairs"]
    assert [(r["dtype"], r["round"]) for r in pairs] == [(d, i) for d in ("float64", "float32") for i in range(2)]
    assert [r["order"] for r in pairs[:2]] == ["headline then yardstick", "yardstick then headline"]
    for r in pairs:
        assert r["devices"] == most and r["draw"] >= 1  # a warm draw, not the one that compiled
        assert r["yardstick"] == yard[(r["dtype"], most)]["agent_steps_per_s"]  # the fake's rate
        assert r["ratio"] == pytest.approx(r["headline"] / r["yardstick"]) and r["headline"] > 0
    ratios = [float(np.median([r["ratio"] for r in pairs if r["dtype"] == d])) for d in ("float32", "float64")]
    by = {t["key"]: t for t in data["targets"]}
    assert by["vs_yardstick"]["measured"] == pytest.approx(ratios)
    assert by["vs_yardstick"]["status"] == ("met" if min(ratios) >= 0.8 else "not met")
    assert "paired rounds" in by["vs_yardstick"]["target"]
    assert by["compile_headline"]["measured"] == pytest.approx(max(r["compile_s"] for r in paper.values()))
    for key in ("independent", "agents_96", "swarm"):  # not in the tiny preset
        assert by[key]["status"] == "not measured", key
    assert {t["key"]: t["status"] for t in data["checks"]}["rss_flat"] == "not measured"
    report = (out / "REPORT.md").read_text()
    for t in data["targets"] + data["checks"]:
        assert t["target"] in report
    # The device sentence is the one for the devices detected now, naming each platform and kind.
    assert bench.device_note(jax.devices()) in report
    for d in jax.devices():
        assert f"{d.platform} ({d.device_kind})" in report


def _rows_bench(**rows):
    machine = dict(devices=[dict(platform="cpu", kind="cpu", id=0, memory=None)], cores=2)
    b = bench.Bench("tiny", bench.PRESETS["tiny"], print, machine, (), None)
    b.rows = rows
    return b


def test_targets_from_rows():
    """The five targets read the right rows: the paper's-three headline at equal devices, float64
    agents and swarms, both parts of a two-part row."""
    head = [dict(dtype=d, mode="cl_gain", metrics=m, devices=n, agent_steps_per_s=rate, compile_s=c)
            for d, m, n, rate, c in (("float64", "paper", 2, 4e7, 4.0), ("float64", "study", 2, 3e7, 6.0),
                                     ("float64", "study", 1, 2e7, 3.0), ("float32", "paper", 2, 9e7, 4.5),
                                     ("float32", "every", 2, 1e7, 9.0))]
    head.append(dict(dtype="float64", mode="none", metrics="study", devices=2, agent_steps_per_s=9e9, compile_s=12.0))
    b = _rows_bench(
        headline=head,
        independent=[dict(dtype="float64", agent_steps_per_s=1.6e7), dict(dtype="float32", agent_steps_per_s=1.0)],
        agents=[dict(dtype="float64", N=6, agent_steps_per_s=2e7, compile_s=3.0),
                dict(dtype="float64", N=96, agent_steps_per_s=1.2e7, compile_s=11.0),
                dict(dtype="float32", N=96, agent_steps_per_s=4e9, compile_s=1.0)],
        swarm=[dict(dtype="float64", N=1000, agent_steps_per_s=2e7), dict(dtype="float64", N=10000,
                                                                          agent_steps_per_s=5e6)],
        yardstick=[dict(dtype="float32", devices=2, agent_steps_per_s=1e8),
                   dict(dtype="float64", devices=2, agent_steps_per_s=4e7),
                   dict(dtype="float64", devices=1, agent_steps_per_s=1.0)],
    )
    got = {t["key"]: (t["measured"], t["status"]) for t in bench.targets(b)}
    assert got == {
        "vs_yardstick": (pytest.approx([0.9, 1.0]), "met"),  # paper's three at 2 devices, f32 then f64
        "agents_96": (pytest.approx([0.6, 11.0]), "not met"),  # the rate meets, the compile does not
        "swarm": ([2e7, 5e6], "not met"),  # N = 10,000 below 1e7
        "independent": (1.6e7, "met"),  # float64 only
        "compile_headline": (4.5, "met"),  # the paper's-three rows, not the study's or the "none" group's
    }
    assert [t["before"] for t in bench.targets(b)] == list(bench.BEFORE.values())


def test_targets_read_the_rounds_measured_side_by_side():
    """Where the run has them, the ratio targets read the rounds timed in turn: the median of the
    paired headline / yardstick rounds at the most devices, and the agents' median per-round ratio
    to N = 6, not the ratio of the tables' rates measured minutes apart."""
    head = [dict(dtype=d, mode="cl_gain", metrics="paper", devices=2, agent_steps_per_s=4e7, compile_s=4.0)
            for d in ("float64", "float32")]
    pairs = [dict(dtype=d, devices=n, round=i, ratio=v) for d, n, i, v in (
        ("float64", 2, 0, 0.7), ("float64", 2, 1, 0.9), ("float64", 2, 2, 0.85),
        ("float32", 2, 0, 1.1), ("float32", 2, 1, 0.5), ("float32", 1, 0, 0.01))]
    b = _rows_bench(
        headline=head, pairs=pairs,
        yardstick=[dict(dtype=d, devices=2, agent_steps_per_s=1.0) for d in ("float64", "float32")],
        agents=[dict(dtype="float64", N=6, agent_steps_per_s=2e7, compile_s=3.0),
                dict(dtype="float64", N=96, agent_steps_per_s=1e7, compile_s=4.0, vs_first=0.55,
                     vs_first_pairs=[0.4, 0.55, 0.6])])
    got = {t["key"]: t for t in bench.targets(b)}
    assert got["vs_yardstick"]["measured"] == pytest.approx([0.8, 0.85])  # medians; the 1-device pair ignored
    assert got["vs_yardstick"]["status"] == "met" and "paired rounds" in got["vs_yardstick"]["target"]
    assert got["agents_96"]["measured"] == pytest.approx([0.55, 4.0])  # not 1e7 / 2e7 = 0.5
    assert bench.pair_medians(pairs[:3]) == {"float64": (pytest.approx(0.85), 0.7, 0.9, 3)}


class _FakeCall:
    """A stand-in for ``KernelCall``: a fixed wall per round, the order of its calls logged."""

    def __init__(self, name, walls, log):
        self.name, self.todo, self.log, self.walls = name, list(walls), log, []
        self.B, self.N, self.n_steps = 1, 1, 1

    def time(self):
        self.log.append(self.name)
        self.walls.append(self.todo.pop(0))
        return self.walls[-1]

    def rate(self, wall):
        return 1.0 / wall


def test_alternating_rounds_reverse_the_order_and_pair_round_by_round():
    from jaxtvfc.analysis import bench_timing

    log: list = []
    a, c = _FakeCall("a", [1.0, 2.0, 4.0], log), _FakeCall("c", [2.0, 2.0, 2.0], log)
    bench_timing.alternate([a, c], 3)
    assert log == ["a", "c", "c", "a", "a", "c"]
    assert bench_timing.paired_ratios(a, c) == pytest.approx([2.0, 1.0, 0.5])  # rate a / rate c per round


def test_kernel_rate_is_the_fastest_of_its_timed_calls(monkeypatch):
    """``kernel_rate(..., reps)``: one call that compiles, then ``reps`` timed calls of the same
    kernel; the rate is the fastest's, the spread the slowest / the fastest."""
    from jaxtvfc import engine
    from jaxtvfc import metrics as metrics_mod
    from jaxtvfc.analysis import bench_timing

    spec, pl = bench.workload_plan(points=2, modes=(bench.HEADLINE_MODE,), metrics="paper")
    g = bench.headline_group(pl)
    calls = []

    def fake_run(cfg, params, key, **kw):
        calls.append(kw["record"].n_steps)
        fields = {f: np.zeros(np.asarray(params.x0).shape[:1]) for f in metrics_mod.Summary._fields}
        return types.SimpleNamespace(summary=metrics_mod.Summary(**fields))

    walls = iter([0.5, 3.0, 1.0, 2.0])  # the compiling call, then three timed calls

    def fake_timed(fn):
        return fn(), next(walls), 0.0

    monkeypatch.setattr(engine, "run", fake_run)
    monkeypatch.setattr(bench_timing, "timed", fake_timed)
    r = bench_timing.kernel_rate(spec, g, 4, 5, "common", reps=3)
    assert calls == [5, 5, 5, 5]
    assert r["reps"] == 3 and r["wall_s"] == 1.0 and r["spread"] == 3.0 and r["compile_s"] == 0.0
    assert r["agent_steps_per_s"] == pytest.approx(4 * g.config.n_agents * 5 / 1.0)


def test_noise_call_draws_what_the_kernel_draws_and_times_it():
    """``NoiseCall``: the per-variant draws alone, one step ahead and carried as the kernels do: its
    output is each variant's sum of every normal the noise mode samples at steps 0 .. T-1 (recomputed
    here step by step, no scan); a row from its fastest call; a shared-noise mode is refused."""
    import jax.numpy as jnp

    from jaxtvfc import engine
    from jaxtvfc.analysis import bench_timing
    from jaxtvfc.params import Params

    spec, pl = bench.workload_plan(points=2, modes=(bench.HEADLINE_MODE,), noise="independent")
    g = bench.headline_group(pl)
    B, T = 4, 3
    call = bench_timing.NoiseCall(spec, g, B, T, "independent")
    call.time()
    call.time()
    mode = engine.as_noise("independent")
    drawn = mode.drawn(g.config, g.params, tuple(f in g.varying for f in Params._fields))
    keys = bench_timing.noise_keys(spec, 1, B, "independent")
    want = np.zeros(B)
    for k in range(T):
        z, _ = mode.sample(g.config, mode.draw(g.config, keys, jnp.int32(k), drawn), B, jnp.float32)
        want += sum(np.asarray(x, np.float64).reshape(-1, B).sum(0) for x in jax.tree_util.tree_leaves(z))
    np.testing.assert_allclose(np.asarray(call.out, np.float64), want, rtol=1e-5, atol=1e-5)
    assert np.all(np.asarray(call.out) != 0)
    r = call.row()
    assert r["reps"] == 2 and r["wall_s"] == min(call.walls) and r["agent_steps_per_s"] == B * 6 * T / r["wall_s"]
    with pytest.raises(ValueError, match="per-variant"):
        bench_timing.NoiseCall(spec, g, B, T, "common")


def test_checks_from_rows():
    b = _rows_bench(
        headline=[dict(dtype="float64", mode="cl_gain", metrics="study", devices=2, agent_steps_per_s=3e7, compile_s=4.0),
                  dict(dtype="float64", mode="cl_gain", metrics="study", devices=1, agent_steps_per_s=2e7,
                       compile_s=3.0),
                  dict(dtype="float32", mode="cl_gain", metrics="study", devices=2, agent_steps_per_s=3e7,
                       compile_s=5.5),
                  dict(dtype="float32", mode="cl_gain", metrics="study", devices=1, agent_steps_per_s=1.5e7,
                       compile_s=3.0),
                  dict(dtype="float64", mode="none", metrics="study", devices=2, agent_steps_per_s=9e9,
                       compile_s=12.0)],
        numpy=[dict(case="numpy_batched", agent_steps_per_s=1e6)],
        memory=[dict(V=10, rss_mb=500.0, table_mb=1.0), dict(V=100, rss_mb=560.0, table_mb=11.0)],
        swarm_memory=[dict(N=1000, record_every=0, estimate_over_peak=0.9),
                      dict(N=3000, record_every=1, estimate_over_peak=1.3),
                      dict(N=10000, record_every=0, estimate_over_peak=0.8)],
        scale=[dict(check="n48_steps20000_record0", measured=0.7), dict(check="n48_steps20000_record1", measured=2.3),
               dict(check="reverse6000_None", measured=14.2), dict(check="reverse6000_step", measured=6.7),
               dict(check="reverse6000_nested", measured=0.2), dict(check="dry_run_100k", measured=75.0),
               dict(check="paper_full", measured=0, detail="40 committed files compared", wall_s=95.0)],
    )
    status = {t["key"]: (t["measured"], t["status"]) for t in bench.checks(b)}
    assert status == {
        "scaling_float32": (pytest.approx(2.0), "met"),
        "scaling_float64": (pytest.approx(1.5), "not met"),
        "vs_numpy_batched": (pytest.approx(30.0), "met"),
        "compile_s": (12.0, "not met"),  # the slowest group
        "rss_flat": (pytest.approx(50 / 500), "met"),  # 60 MB growth, 10 MB of it the table
        "swarm_memory": (pytest.approx(1.3), "not met"),  # the farthest of the three from 1
        "scale_n48_0": (0.7, "met"),
        "scale_n48_1": (2.3, "not met"),  # outside 2x
        "scale_reverse": (0.2, "met"),  # nested < step < none, below 1.9 MiB
        "scale_dry_run": (75.0, "not met"),  # over 60 s
        "scale_paper": (0, "met"),  # no file differs from results/paper
    }


def test_device_note_names_what_was_detected():
    cpu = types.SimpleNamespace(platform="cpu", device_kind="cpu")
    gpu = types.SimpleNamespace(platform="gpu", device_kind="NVIDIA H100 80GB HBM3")
    only_cpu = bench.device_note([cpu])
    assert "1 x cpu (cpu)" in only_cpu and "accelerators: none" in only_cpu
    with_gpu = bench.device_note([gpu, gpu])
    assert "2 x gpu (NVIDIA H100 80GB HBM3)" in with_gpu and "accelerators: gpu (NVIDIA H100 80GB HBM3)" in with_gpu
    assert "default device, gpu (NVIDIA H100 80GB HBM3)" in with_gpu


def _machine(platform, memory):
    return dict(accelerator=platform != "cpu", devices=[dict(platform=platform, kind="k", id=0, memory=memory)])


@pytest.mark.slow  # 5 s in the measured default run: out of the few-minute suite
def test_batch_sizes_go_to_1e6_on_a_gpu_and_are_checked_against_its_memory():
    sizes, notes = bench.plan_batch_sizes("full", _machine("gpu", 80 * 2**30))
    assert sizes == (1_000, 10_000, 100_000, 1_000_000) and notes == []
    # A small device: the default cap drops what does not fit (and says so) ...
    sizes, notes = bench.plan_batch_sizes("full", _machine("gpu", 2 * 2**30))
    assert sizes and max(sizes) < 1_000_000 and notes and "1,000,000" in notes[-1]
    # ... an explicit --max-batch that does not fit is refused before anything runs.
    with pytest.raises(ResourceError, match="--max-batch"):
        bench.plan_batch_sizes("full", _machine("gpu", 2 * 2**30), max_batch=1_000_000)
    with pytest.raises(ResourceError, match="--max-batch: must be >= 1"):
        bench.plan_batch_sizes("full", _machine("gpu", 2 * 2**30), max_batch=0)
    assert bench.plan_batch_sizes("quick", _machine("gpu", 80 * 2**30))[0][-1] == 100_000
    assert bench.plan_batch_sizes("full", _machine("cpu", None), max_batch=3000)[0] == (1_000, 3_000)


def test_device_preset_is_refused_on_cpu_and_sized_for_an_accelerator(tmp_path):
    args = types.SimpleNamespace(out=str(tmp_path / "dev"), quick=False, preset="device", force=False,
                                 max_batch=None, yardstick=None)
    if not any(d.platform != "cpu" for d in jax.devices()):
        with pytest.raises(ResourceError, match="--preset: device needs an accelerator"):
            bench.main(args)
        assert not (tmp_path / "dev").exists()  # refused before anything is written
    with pytest.raises(ResourceError, match="--preset"):
        bench.check_preset("device", dict(accelerator=False, devices=[dict(platform="cpu", kind="cpu")] * 2))
    bench.check_preset("device", dict(accelerator=True, devices=[]))  # allowed
    with pytest.raises(ResourceError, match="--quick is --preset quick"):
        bench.main(types.SimpleNamespace(**dict(vars(args), quick=True)))
    # The headline kernel at B = 1e5 and 1e6, checked against the device's memory.
    assert bench.plan_batch_sizes("device", _machine("gpu", 80 * 2**30))[0] == (100_000, 1_000_000)


def test_scaled_grid_keeps_the_axes_and_their_ranges():
    doc, _ = bench.workload_document(points=5, modes=("cl_gain",))
    grid = {e["key"]: e for e in doc["sweep"]["grid"]}
    shipped, _ = bench.workload_document()
    ship = {e["key"]: e for e in shipped["sweep"]["grid"]}
    assert set(grid) == set(ship)
    bias = grid["attack[0].bias"]["values"]
    assert len(bias) == 5 and bias[0] == pytest.approx(ship["attack[0].bias"]["values"][0])
    assert bias[-1] == pytest.approx(ship["attack[0].bias"]["values"][-1])
    assert np.all(np.diff(np.log(-np.asarray(bias)[:, 0])) > 0)  # geometric, in order
    assert grid["gains.kappa_g"]["logspace"] == ship["gains.kappa_g"]["logspace"][:2] + [5]
    assert grid["scenario.mode"]["values"] == ["cl_gain"]


def test_absent_yardstick_is_reported(tmp_path):
    path, looked = bench.find_yardstick(tmp_path / "missing.py")
    assert path is None and "missing.py" in looked
    machine = dict(devices=[dict(platform="cpu", kind="cpu", id=0, memory=None)], cores=2, yardstick_looked=looked)
    b = bench.Bench("tiny", bench.PRESETS["tiny"], lambda *a: None, machine, (), None)
    assert bench.measure_yardstick(b) == []
    assert "absent" in b.notes["yardstick"][0] and "missing.py" in b.notes["yardstick"][0]


def test_section_registry_takes_a_new_section():
    names = [s.name for s in bench.SECTIONS]
    assert names[0] == "headline" and len(set(names)) == len(names)
    try:
        @bench.section("extra", "An extra section", columns=("engine", "agent_steps_per_s"))
        def measure_extra(b):
            return [dict(engine="e", agent_steps_per_s=1.5e6, ignored=1)]

        machine = dict(devices=[], cores=1)
        b = bench.Bench("tiny", bench.PRESETS["tiny"], print, machine, (), None)
        b.rows["extra"] = measure_extra(b)
        sec = bench.SECTIONS[-1]
        assert sec.name == "extra" and sec.measure is measure_extra
        lines = bench.table_lines(b.rows["extra"], sec.columns)
        assert lines[0] == "| engine | agent_steps_per_s |" and lines[2] == "| e | 1.5e+06 |"
    finally:
        bench.SECTIONS[:] = [s for s in bench.SECTIONS if s.name != "extra"]


def test_the_yardstick_runs_right_after_the_headline():
    """The targets' ratio is measured a minute apart, not at the two ends of the run, then in
    paired rounds; the other sections keep the registry's order."""
    order = [s.name for s in bench.run_order(bench.SECTIONS)]
    assert order[:3] == ["headline", "yardstick", "pairs"]
    rest = [s.name for s in bench.SECTIONS if s.name not in ("headline", "yardstick", "pairs")]
    assert order[3:] == rest and sorted(order) == sorted(s.name for s in bench.SECTIONS)


def test_hlo_inventory_counts_elementwise_arithmetic():
    import jax.numpy as jnp

    x = jnp.ones((100,), jnp.float64)
    txt = jax.jit(lambda v: jnp.sqrt(v * 2.0 + 1.0)).lower(x).compile().as_text()
    inv = bench.hlo_inventory(txt, 100)
    assert inv["ops"]["f64"] == 3.0  # multiply, add, sqrt per element; broadcasts not counted
    assert inv["kernels"] >= 1


def test_quick_refuses_a_full_benchmark_directory(tmp_path):
    (tmp_path / "run_info.json").write_text(json.dumps(dict(preset="full")))
    args = types.SimpleNamespace(out=str(tmp_path), quick=True, force=False, max_batch=None, yardstick=None)
    from jaxtvfc.io import OutputError

    with pytest.raises(OutputError, match="holds a full benchmark"):
        bench.main(args)


@pytest.mark.slow
def test_engines_section_agree():
    """The four engines of the comparison give the same summaries on one small chunk."""
    import dataclasses

    import jax.random as jr

    import jaxtvfc
    from jaxtvfc import io as _io
    from jaxtvfc import engine

    sc = jaxtvfc.load_scenario(_io.sweeps_dir() / "studies" / "base_sim.toml")
    cfg = dataclasses.replace(sc.config, mode="cl_gain", duration=0.5)
    p = engine.broadcast_params(sc.params, 3)
    p = p._replace(attack_bias=p.attack_bias * np.arange(1.0, 4.0)[:, None, None])  # (B, N, n)
    rows = {e: bench.engine_rate(cfg, p, jr.key(0), e, 40) for e, _ in bench.ENGINE_CASES}
    ref = rows["soa"]["summary"]
    for e, r in rows.items():
        assert np.isfinite(r["agent_steps_per_s"])
        for a, c in zip(r["summary"], ref):
            np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-9, atol=1e-12, err_msg=e)


def test_compile_clock_counts_nested_events_once(monkeypatch):
    """Nested compile events (a trace inside a trace) count once: the union of their intervals."""
    from jaxtvfc.analysis import bench_timing

    clock = bench.CompileClock()
    now = iter([10.0, 12.0, 20.0, 30.0])
    monkeypatch.setattr(bench_timing.time, "perf_counter", lambda: next(now))
    ev = bench.COMPILE_EVENTS
    clock(ev[0], 1.0)   # [9, 10]  inner trace
    clock(ev[0], 4.0)   # [8, 12]  the outer trace around it
    clock(ev[2], 3.0)   # [17, 20] backend compile
    clock("/jax/other", 5.0)  # not a compile event
    assert clock.total == pytest.approx(4.0 + 3.0)


def test_bench_uses_only_public_apis():
    """The bench's modules import no private module or name of the package (``jaxtvfc.x._y``,
    ``from jaxtvfc.x import _y``) and nothing of the test suite: it times what users run and works
    from an installed wheel."""
    import ast
    from pathlib import Path

    found = []
    for path in sorted(Path(bench.__file__).parent.glob("bench*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                mods, names = [node.module], [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                mods, names = [a.name for a in node.names], []
            else:
                continue
            for m in mods:
                if m.split(".")[0] == "tests" or (m.startswith("jaxtvfc") and any(
                        p.startswith("_") for p in m.split("."))):
                    found.append(f"{path.name}: {m}")
                if m.startswith("jaxtvfc"):
                    found += [f"{path.name}: {m}.{n}" for n in names if n.startswith("_")]
        assert "tests/" not in path.read_text(), path.name
    assert found == []


def test_step_attribution_counts_by_source_function(tmp_path):
    """Each arithmetic instruction of the optimized step is counted once, under the function that
    holds its source line: closed form on a known scan (2 element-ops per element in each of three
    functions, the nested one by its qualified name), and the rows sum to the body's total."""
    import importlib.util

    src = tmp_path / "known_step.py"
    src.write_text(
        "import jax, jax.numpy as jnp\n"
        "def inner(x):\n    return jnp.sin(x) * 3.0\n"
        "def middle(x):\n    y = inner(x) + 1.0\n    return jnp.exp(y)\n"
        "def outer(x):\n"
        "    def body(c, _):\n        return middle(c) - c * 2.0, None\n"
        "    return jax.lax.scan(body, x, None, length=5)[0]\n")
    spec = importlib.util.spec_from_file_location("known_step", src)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = jax.jit(mod.outer).lower(jax.numpy.ones(16, jax.numpy.float32)).compile().as_text()
    att = bench.step_attribution(text, 16)  # one iteration advances 16 "agent-steps"
    f32 = {r["function"]: r["ops"].get("f32", 0.0) for r in att["rows"]}
    assert {k: v for k, v in f32.items() if v} == {"inner": 2.0, "middle": 2.0, "outer.body": 2.0}
    assert {r["file"] for r in att["rows"] if r["function"] == "inner"} == {"known_step.py"}
    for kind, v in att["total"].items():
        assert sum(r["ops"].get(kind, 0.0) for r in att["rows"]) == pytest.approx(v)
    assert att["total"]["f32"] == 6.0 and att["fused_loops"] >= 1 and att["num_partitions"] == 1
    assert sum(r["total"] for r in att["rows"]) == pytest.approx(sum(att["total"].values()))
    assert bench.hlo_inventory(text, 16)["ops"]["f32"] >= att["total"]["f32"]  # the whole module holds the step


@pytest.mark.slow  # a fresh process compiles the headline kernel (tiny grid) and dumps its HLO
def test_headline_kernel_is_attributed_to_the_model():
    """The scalarized kernel's instructions carry the model's source lines (not the interpreter's):
    the estimator, the detector and the metrics are found in the sweep's kernel of the headline."""
    from jaxtvfc.analysis import bench_hlo

    att = bench_hlo.headline_attribution("float32", 2)
    files = {r["file"]: 0.0 for r in att["rows"]}
    for r in att["rows"]:
        files[r["file"]] += r["total"]
    assert {"jaxtvfc/estimator.py", "jaxtvfc/detector.py"} <= set(files)
    assert any(f.startswith("jaxtvfc/metrics/") for f in files), sorted(files)  # the metrics package
    assert files.get("jaxtvfc/engine/_soa.py", 0.0) < 0.05 * sum(files.values())
    assert att["variants"] == 4 and att["N"] == 6


@pytest.mark.slow  # two fresh processes compile the agents kernels (N = 6 soa, N = 96 swarm) and dump them
def test_swarm_kernel_is_attributed_to_the_model():
    """The row engine's instructions carry the model's source lines too, and the side-by-side table
    of the two kernels differences them function by function."""
    from jaxtvfc.analysis import bench_hlo

    rows = []
    for N in (6, 96):
        att = bench_hlo.agents_attribution("float32", N, 16)
        rows += [dict(r, engine=att["engine"]) for r in bench_hlo._rows_of(f"agents N = {N}", "float32", att)]
        files: dict = {}
        for r in att["rows"]:
            files[r["file"]] = files.get(r["file"], 0.0) + r["total"]
        assert {"jaxtvfc/estimator.py", "jaxtvfc/detector.py", "jaxtvfc/controller.py"} <= set(files)
        assert files.get(f"jaxtvfc/engine/_{att['engine']}.py", 0.0) < 0.05 * sum(files.values())
        assert att["engine"] == ("soa" if N == 6 else "swarm") and att["variants"] == 16
    text = "\n".join(bench_hlo._render_agents(rows))
    assert "N = 96 - N = 6" in text and "`kl_gaussian`" in text


def test_agents_attribution_table_differences_each_function():
    """The agents table: per function, each N's count and the last minus the first, largest
    difference first; the functions past the top rows summed in one row; totals in the header."""
    from jaxtvfc.analysis import bench_hlo

    def row(N, fn, total):
        return dict(kernel=f"agents N = {N}", dtype="float64", function=fn, file="m.py", total=total, N=N,
                    engine="soa" if N == 6 else "swarm", fused_loops=10 * N)

    rows = [row(6, "a", 10.0), row(6, "b", 5.0), row(96, "a", 12.0), row(96, "b", 25.0), row(96, "c", 3.0)]
    rows += [row(96, f"x{i}", 0.5) for i in range(bench_hlo.TOP)]
    L = bench_hlo._render_agents(rows)
    body = [ln for ln in L if ln.startswith("| `")]
    assert body[0] == "| `b` | m.py | 5.0 | 25.0 | +20.0 |"
    assert body[1] == "| `c` | m.py | 0.0 | 3.0 | +3.0 |" and body[2] == "| `a` | m.py | 10.0 | 12.0 | +2.0 |"
    assert L[-2] == "| (3 other functions) | | 0.0 | 1.5 | +1.5 |"
    assert "N = 6 (`soa`, 60 fused loops): 15, N = 96 (`swarm`, 960 fused loops): 46" in L[0]
    assert "3.07x" in L[0]
    assert bench_hlo._render_agents([r for r in rows if r["N"] == 6]) == []  # one N: nothing to compare


def test_one_core_pins_every_thread_and_restores_them():
    """The 1-device rows run with every thread of the process on one core (threads started while
    pinned included), and the affinity is what it was afterwards."""
    import os
    import threading

    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.sched_getaffinity(0)
    started = threading.Event()
    stop = threading.Event()
    with bench.one_core() as core:
        assert core == min(before)
        t = threading.Thread(target=lambda: (started.set(), stop.wait(10)))
        t.start()
        started.wait(10)
        for tid in os.listdir("/proc/self/task"):
            assert os.sched_getaffinity(int(tid)) == {core}, tid
    for tid in os.listdir("/proc/self/task"):
        assert os.sched_getaffinity(int(tid)) == before, tid
    stop.set()
    t.join()


@pytest.mark.parametrize("metrics", bench.METRIC_LISTS)
def test_rows_beside_the_headline_run_the_sweeps_metric_groups(monkeypatch, metrics):
    """``kernel_rate`` (independent noise, agents, swarms, batch sizes) calls the engine with the
    metric groups ``jaxtvfc sweep`` computes for the same spec, never every group regardless."""
    from jaxtvfc import engine
    from jaxtvfc import metrics as metrics_mod
    from jaxtvfc.sweep import pipeline

    spec, pl = bench.workload_plan(points=2, modes=(bench.HEADLINE_MODE,), metrics=metrics)
    g = bench.headline_group(pl)
    seen = []

    def fake_run(cfg, params, key, **kw):
        seen.append(kw["metric_groups"])
        fields = {f: np.zeros(np.asarray(params.x0).shape[:1]) for f in metrics_mod.Summary._fields}
        return types.SimpleNamespace(summary=metrics_mod.Summary(**fields))

    monkeypatch.setattr(engine, "run", fake_run)
    bench.kernel_rate(spec, g, 4, 3, "common")
    want = pipeline.metric_groups(spec)
    assert seen == [want, want]
    assert want == {"paper": ("core", "restoration"), "study": ("core", "detection", "restoration", "window"),
                    "every": metrics_mod.ALL_GROUPS}[metrics]


def test_regenerated_manifest_is_compared_by_its_content(tmp_path):
    """The full-paper check compares files byte for byte, but a run manifest by what it computed:
    its times, host and commit may differ (they always do), its numbers may not."""
    import json

    from jaxtvfc import io
    from jaxtvfc.analysis import bench_memory

    committed, fresh = tmp_path / "committed", tmp_path / "fresh"
    for d in (committed, fresh):
        d.mkdir()
        (d / "table.csv").write_text("a,b\n1,2\n")
    doc = dict(command="paper", seeds=32, growth_fit=dict(mean=8.75), started="t0", wall_s=71.4,
               git=dict(commit="abc"), load_avg=[1.0, 1.0, 1.0], groups=[dict(batch=69, wall_s=14.1)])
    (committed / io.MANIFEST).write_text(json.dumps(doc))
    (fresh / io.MANIFEST).write_text(json.dumps(dict(doc, started="t1", wall_s=60.0, git=dict(commit="def"),
                                                     groups=[dict(batch=69, wall_s=15.6)])))
    assert bench_memory._same_files(fresh, committed) == (2, [])
    (fresh / io.MANIFEST).write_text(json.dumps(dict(doc, groups=[dict(batch=70, wall_s=14.1)])))
    assert bench_memory._same_files(fresh, committed) == (2, [io.MANIFEST])
    (fresh / io.MANIFEST).write_text(json.dumps(doc))
    assert bench_memory._same_files(fresh, committed) == (2, [])
    (fresh / io.MANIFEST).write_text(json.dumps(dict(doc, growth_fit=dict(mean=8.76))))
    assert bench_memory._same_files(fresh, committed) == (2, [io.MANIFEST])
    (fresh / "table.csv").write_text("a,b\n1,3\n")
    assert bench_memory._same_files(fresh, committed)[1] == [io.MANIFEST, "table.csv"]


def test_agents_and_swarms_compile_every_size_then_time_them_in_rounds(monkeypatch):
    """The agents and swarm sections compile each N first, then time every N once per round (the
    order reversed every other round); each row is its N's fastest call, and an agents row beside
    the first N carries the median of the rounds' ratios to it."""
    from jaxtvfc.analysis import bench_sweep

    log: list = []
    walls = {6: [1.0, 2.0, 1.0], 96: [8.0, 4.0, 16.0], 1000: [1.0, 1.0, 1.0], 10000: [2.0, 3.0, 2.0]}

    class Fake(_FakeCall):
        def __init__(self, spec, g, B, steps, noise):
            super().__init__(g.config.n_agents, walls[g.config.n_agents], log)
            self.B, self.N, self.n_steps, self.compile_s = B, g.config.n_agents, steps, 0.5
            log.append(f"compile {self.N}")

        def rate(self, wall):
            return self.B * self.N * self.n_steps / wall

        def row(self):
            w = min(self.walls)
            return dict(N=self.N, B=self.B, n_steps=self.n_steps, compile_s=self.compile_s, wall_s=w,
                        agent_steps_per_s=self.rate(w), reps=len(self.walls), spread=max(self.walls) / w)

    monkeypatch.setattr(bench_sweep, "KernelCall", Fake)
    # the timing protocol only: a group is its agent count (the planning is tested elsewhere)
    monkeypatch.setattr(bench_sweep, "workload_plan", lambda modes, n_agents: (None, n_agents))
    monkeypatch.setattr(bench_sweep, "headline_group", lambda N: types.SimpleNamespace(
        config=types.SimpleNamespace(n_agents=N, n_edges=N + 2, n_steps=6000)))
    machine = dict(devices=[dict(platform="cpu", kind="cpu", id=0, memory=None)], cores=2)
    P = dict(bench.PRESETS["tiny"], dtypes=("float64",), agents=(6, 96), agents_B=4, reps=3,
             swarm=(1000, 10000), swarm_B=8, swarm_steps=2, swarm_dtypes=("float64",))
    b = bench.Bench("tiny", P, lambda *a: None, machine, (), None)
    rows = bench_sweep.measure_agents(b)
    assert log == ["compile 6", "compile 96", 6, 96, 96, 6, 6, 96]
    by = {r["N"]: r for r in rows}
    assert by[6]["wall_s"] == 1.0 and by[96]["wall_s"] == 4.0 and by[96]["spread"] == 4.0
    steps = {N: by[N]["n_steps"] for N in (6, 96)}
    pairs = [(96 * steps[96] / w96) / (6 * steps[6] / w6) for w6, w96 in zip(walls[6], walls[96])]
    assert by[96]["vs_first_pairs"] == pytest.approx(pairs) and by[96]["vs_first"] == pytest.approx(np.median(pairs))
    assert "vs_first" not in by[6]
    log.clear()
    rows = bench_sweep.measure_swarm(b)
    assert log == ["compile 1000", "compile 10000", 1000, 10000, 10000, 1000, 1000, 10000]
    assert [r["E"] for r in rows] == [1002, 10002]
    assert [r["wall_s"] for r in rows] == [1.0, 2.0] and all(r["reps"] == 3 for r in rows)
