"""Host-side tables of results (pandas): the end of the pipeline.

pandas is imported here and nowhere else in the library (STYLE A3), and only when a table is
built, so ``import jaxtvfc`` does not pay for it.

* :func:`summary_frame`: batched :class:`~jaxtvfc.metrics.Summary` -> one row per scenario;
* :func:`timeseries_frame`: one recorded trajectory (:class:`~jaxtvfc.StepOut`) -> one row per
  recorded step.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from jaxtvfc import metrics

__all__ = ["SUMMARY_SCALARS", "summary_frame", "timeseries_frame"]

SUMMARY_SCALARS = [f for f in metrics.Summary._fields if f not in ("detection_delay", "detected")]


def summary_frame(summary: metrics.Summary, extra: Optional[dict] = None):
    """Long-form table of batched summaries: one row per scenario, per-agent columns suffixed."""
    import pandas as pd

    data = {}
    s = {k: np.asarray(v) for k, v in summary._asdict().items()}
    B = s["restoration"].reshape(-1).shape[0]
    for name in SUMMARY_SCALARS:
        data[name] = s[name].reshape(B)
    for name in ("detection_delay", "detected"):
        arr = s[name].reshape(B, -1)
        for i in range(arr.shape[1]):
            data[f"{name}_{i + 1}"] = arr[:, i]
    for k, v in (extra or {}).items():
        data[k] = np.broadcast_to(np.asarray(v), (B,))
    return pd.DataFrame(data)


def timeseries_frame(traj) -> Any:
    """Per-step table of one recorded trajectory (columns per agent and axis)."""
    import pandas as pd

    t = {k: np.asarray(v) for k, v in traj._asdict().items()}
    data = {"time": t["time"], "index": t["index"], "index_ref": t["index_ref"],
            "diverged": t["diverged"]}
    N, n = t["position"].shape[1:]
    axes = "xyz"[:n]
    for i in range(N):
        for name in ("position", "gps", "estimate", "desired"):
            for a, ax in enumerate(axes):
                data[f"{name}_{ax}_{i + 1}"] = t[name][:, i, a]
        for name in ("kl", "beta", "kappa_g", "accepted", "attack_active"):
            data[f"{name}_{i + 1}"] = t[name][:, i]
    return pd.DataFrame(data)
