"""Figure of a calibration study (``jaxtvfc calibrate STUDY.toml``): per mode reading, each row's
fitted metric against its target, and the loss of every start over the Adam steps."""

from __future__ import annotations

import numpy as np

import jaxtvfc.analysis.style  # noqa: F401  (the package's figure style, applied to rcParams on import)


def calibration_figure(results: dict):
    """``results``: mode reading -> the report of :func:`jaxtvfc.sensitivity.calibrate.calibrate`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = list(results)
    fig, axes = plt.subplots(2, len(modes), figsize=(3.4 * len(modes), 5.6), constrained_layout=True, squeeze=False)
    for j, mode in enumerate(modes):
        rep = results[mode]
        labels = [t["label"].split(":")[0] for t in rep["targets"]]
        x = np.arange(len(labels))
        ax = axes[0, j]
        ax.bar(x - 0.2, [100 * t["target"] for t in rep["targets"]], 0.4, label="paper (target)", color="0.6")
        ax.bar(x + 0.2, [100 * t["fitted"] for t in rep["targets"]], 0.4, label="fitted", color="C0")
        ax.set_xticks(x, labels, rotation=25, fontsize=7, ha="right")
        ax.set_ylabel("Rbar_s^exp [%]")
        ax.set_title(f"mode reading `{mode}`", fontsize=9)
        if j == 0:
            ax.legend(fontsize=7)
        ax = axes[1, j]
        hist = np.asarray(rep["history"])
        for s in range(hist.shape[1]):
            ax.semilogy(hist[:, s], marker="o", ms=3, label=f"start {s}")
        ax.set_xlabel("Adam step")
        ax.set_ylabel("loss (sum of squared scaled residuals)")
        if j == 0:
            ax.legend(fontsize=7)
    return fig
