"""``jaxtvfc bench`` in a tiny in-process run: report files written, numbers finite."""

import csv
import json

import numpy as np

from analysis import bench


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
    assert "Throughput" in report and "No GPU" in report and "Targets" in report
    json.loads((tmp_path / "bench.json").read_text())


def test_hlo_inventory_counts_elementwise_arithmetic():
    import jax
    import jax.numpy as jnp

    x = jnp.ones((100,), jnp.float64)
    txt = jax.jit(lambda v: jnp.sqrt(v * 2.0 + 1.0)).lower(x).compile().as_text()
    inv = bench.hlo_inventory(txt, 100)
    assert inv["ops"]["f64"] == 3.0  # multiply, add, sqrt per element; broadcasts not counted
    assert inv["kernels"] >= 1
