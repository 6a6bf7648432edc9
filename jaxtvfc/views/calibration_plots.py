"""Figure of a calibration study (``jaxtvfc calibrate STUDY.toml``): per mode reading, each row's
value at the default and the calibrated numbers (held-out seeds) against its target, and the rows
along the tolerance slice of the tuning rate."""

from __future__ import annotations

import numpy as np

from jaxtvfc.views.style import PALETTE, styled


@styled
def calibration_figure(results: dict):
    """``results``: mode reading -> the report of :func:`jaxtvfc.sensitivity.calibrate.calibrate`."""
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    modes = list(results)
    fig, axes = plt.subplots(2, len(modes), figsize=(2.4 * len(modes), 4.2), constrained_layout=True, squeeze=False)
    for j, mode in enumerate(modes):
        rep = results[mode]
        labels = [t["label"].split(":")[0] for t in rep["targets"]]
        vals = rep["check"]["values"]
        x = np.arange(len(labels))
        ax = axes[0, j]
        ax.bar(x - 0.27, [100 * t["target"] for t in rep["targets"]], 0.27, label="paper (target)", color="0.6")
        for k, (key, name, c) in enumerate((("default_held_out", "default", PALETTE[1]),
                                            ("calibrated_held_out", "calibrated", PALETTE[0]))):
            y = [100 * vals[t["label"]][key] for t in rep["targets"]]
            e = [100 * 1.96 * vals[t["label"]][key + "_se"] for t in rep["targets"]]
            ax.bar(x + 0.27 * k, y, 0.27, yerr=e, label=f"{name} (held-out seeds)", color=c)
        ax.set_xticks(x, labels, rotation=25, ha="right")
        ax.set_ylabel("Rbar_s^exp [%]")
        ax.set_title(f"mode reading `{mode}`")
        if j == 0:
            ax.legend()
        ax = axes[1, j]
        sl = rep["tolerance"].get("slice")
        if sl:
            for k, t in enumerate(rep["targets"]):
                y = 100 * np.asarray(sl["fitted"][t["label"]])
                e = 100 * 1.96 * np.asarray(sl["se"][t["label"]])
                c = PALETTE[k % len(PALETTE)]
                ax.errorbar(sl["values"], y, yerr=e, marker="o", ms=2, color=c, label=labels[k])
                ax.axhspan(100 * t["target"] * 0.9, 100 * t["target"] * 1.1, color=c, alpha=0.15, lw=0)
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel(f"{sl['key'].split('.')[-1]} (slice; others calibrated)")
            ax.set_ylabel("Rbar_s^exp [%] (fit seeds)")
            if j == 0:
                ax.legend()
    return fig
