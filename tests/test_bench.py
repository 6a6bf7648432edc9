"""``jaxtvfc bench`` in a tiny in-process run: report files written, numbers finite."""

import csv
import json
import types

import jax
import numpy as np

from jaxtvfc.analysis import bench


def test_tiny_bench_writes_report(tmp_path):
    data = bench.run(tmp_path, "tiny", log=lambda *a: None)
    for name in ("REPORT.md", "throughput.csv", "throughput.png", "bench.json"):
        assert (tmp_path / name).stat().st_size > 0, name
    with open(tmp_path / "throughput.csv") as fh:
        rows = list(csv.DictReader(fh))
    impls = {r["impl"] for r in rows}
    assert {"jax", "numpy_plain", "numpy_batched"} <= impls
    thr = np.array([float(r["agent_steps_per_s"]) for r in rows])
    assert np.all(np.isfinite(thr)) and np.all(thr > 0)
    assert all(r["finite"] == "True" for r in rows)
    dtypes = {(r["dtype"], r["out_dtype"]) for r in rows if r["impl"] == "jax"}
    assert dtypes == {("float64", "float64"), ("float32", "float32")}
    assert data["recompile"]["ok"]
    assert data["checks"]["numpy_batched_vs_jax"] < 1e-10
    assert data["checks"]["numpy_plain_vs_jax"] < 1e-10
    report = (tmp_path / "REPORT.md").read_text()
    assert "Throughput" in report and "Targets" in report
    # The device sentence is the one for the devices detected now, naming each platform and kind.
    assert bench.device_note(jax.devices()) in report
    for d in jax.devices():
        assert f"{d.platform} ({d.device_kind})" in report
    json.loads((tmp_path / "bench.json").read_text())


def test_device_note_names_what_was_detected():
    cpu = types.SimpleNamespace(platform="cpu", device_kind="cpu")
    gpu = types.SimpleNamespace(platform="gpu", device_kind="NVIDIA H100 80GB HBM3")
    only_cpu = bench.device_note([cpu])
    assert "1 x cpu (cpu)" in only_cpu and "No GPU" in only_cpu
    with_gpu = bench.device_note([gpu, gpu])
    assert "2 x gpu (NVIDIA H100 80GB HBM3)" in with_gpu and "No GPU" not in with_gpu
    assert "default device, gpu (NVIDIA H100 80GB HBM3)" in with_gpu


def test_hlo_inventory_counts_elementwise_arithmetic():
    import jax.numpy as jnp

    x = jnp.ones((100,), jnp.float64)
    txt = jax.jit(lambda v: jnp.sqrt(v * 2.0 + 1.0)).lower(x).compile().as_text()
    inv = bench.hlo_inventory(txt, 100)
    assert inv["ops"]["f64"] == 3.0  # multiply, add, sqrt per element; broadcasts not counted
    assert inv["kernels"] >= 1
