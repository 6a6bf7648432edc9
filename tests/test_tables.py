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


def test_metric_names_are_summary_fields_split_by_their_agent_axis():
    """``SUMMARY_SCALARS`` and ``SUMMARY_PER_AGENT`` partition ``Summary``'s fields in order, split
    by the shape each field really has in a run (one number, or one per agent)."""
    import jax

    import jaxtvfc

    assert tables.SUMMARY_SCALARS + tables.SUMMARY_PER_AGENT == tuple(
        f for f in metrics.Summary._fields if f in tables.SUMMARY_SCALARS) + tuple(
        f for f in metrics.Summary._fields if f in tables.SUMMARY_PER_AGENT)
    assert set(tables.SUMMARY_SCALARS) | set(tables.SUMMARY_PER_AGENT) == set(metrics.Summary._fields)
    assert not set(tables.SUMMARY_SCALARS) & set(tables.SUMMARY_PER_AGENT)
    sc = jaxtvfc.make_scenario(scenario=dict(n_agents=4, duration=0.2, record_every=0))
    shapes = jax.eval_shape(lambda: jaxtvfc.simulate(sc, jax.random.key(0), record_every=0).summary)
    for f in metrics.Summary._fields:
        assert getattr(shapes, f).shape == ((4,) if f in tables.SUMMARY_PER_AGENT else ()), f
