"""Host-side tables (:mod:`jaxtvfc.tables`): one row per scenario / per recorded step."""

from __future__ import annotations

import numpy as np

from jaxtvfc import metrics, tables


def _summary(B=3, N=4):
    fields = {}
    for name in metrics.Summary._fields:
        if name in ("detection_delay", "detected"):
            fields[name] = np.arange(B * N).reshape(B, N) if name == "detection_delay" else np.ones((B, N), bool)
        elif name in ("recovered", "diverged"):
            fields[name] = np.zeros(B, bool)
        else:
            fields[name] = np.arange(B, dtype=np.float64) + 0.5
    return metrics.Summary(**fields)


def test_summary_frame_one_row_per_scenario():
    df = tables.summary_frame(_summary(), extra=dict(seed=7, mode=np.array(["a", "b", "c"])))
    assert len(df) == 3
    assert set(tables.SUMMARY_SCALARS) <= set(df.columns)
    assert [c for c in df.columns if c.startswith("detection_delay_")] == [f"detection_delay_{i}" for i in range(1, 5)]
    np.testing.assert_array_equal(df["detection_delay_2"], [1, 5, 9])
    assert list(df["seed"]) == [7, 7, 7] and list(df["mode"]) == ["a", "b", "c"]
