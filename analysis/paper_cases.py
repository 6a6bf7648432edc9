"""The cases of ``jaxtvfc paper`` (:mod:`jaxtvfc.analysis.paper`) and the statistics every output reads.

The paper's scenario files (:data:`SWEEPS`, one per :data:`CASES` entry saying which figure or
table it serves), the paper's own Table I values (quoted for comparison), the metrics the tables
report, the Monte Carlo statistics (:func:`mc_stats`: mean, Student-t interval of the mean,
2.5-97.5 % spread) and the quantities the claims derive from the recorded trajectories
(:func:`xi_growth_rate`, :func:`kappa_recovery`).
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from jaxtvfc import io as _io

#: The paper's scenario files: ``sweeps/paper`` in a checkout, package data in a wheel.
SWEEPS = _io.sweeps_dir() / "paper"

#: Table I of the paper (Scenario 1, experiments), Rbar_s^exp in percent.
PAPER_TABLE1 = {
    "exp_s1_normal": 0.0,
    "exp_s1_additive_none": 23.78,
    "exp_s1_additive_clgain": 8.48,
    "exp_s1_add_unstable_clgain": 8.99,
}
PAPER_TABLE1_NOR_INTEGRAL = 24.61  # caption of Table I: int_15^40 Nor(I) dt

TABLE1_ROWS = [
    ("exp_s1_normal", "Normal (attack-free)", "-"),
    ("exp_s1_additive_none", "Additive attack at t_a1 = 15 s", "No"),
    ("exp_s1_additive_clgain", "Additive attack at t_a1 = 15 s", "Yes"),
    ("exp_s1_add_unstable_clgain", "Additive at t_a1 = 15 s + unstable at t_a4 = 20 s", "Yes"),
]


@dataclasses.dataclass(frozen=True)
class Case:
    """One case of the reproduction.

    Attributes:
        name: TOML stem in ``sweeps/paper``.
        figure: which figure / table of the paper it serves.
        noisy: Monte Carlo over seeds (else one noise-free run).
        twin_of: attack-free case whose trajectories are read from the twin of this attacked case;
            its summary comes from the twin's Params run as rows of the attacked case's group.
    """

    name: str
    figure: str
    noisy: bool = True
    twin_of: Optional[str] = None


CASES = [
    Case("sim_fig3a_no_attack", "Fig. 3a", False, twin_of="sim_fig3b_hybrid1"),
    Case("sim_fig3b_hybrid1", "Fig. 3b, Fig. 4 left", False),
    Case("sim_fig4l_additive1", "Fig. 4 left", False),
    Case("sim_fig4r_add1_hybrid4", "Fig. 4 right", False),
    Case("sim_fig4r_add1_unstable4", "Fig. 4 right", False),
    *[
        Case(f"sim_res_{k}_{m}", "Figs. 9-12")
        for k in ("unstable", "uhybrid")
        for m in ("none", "cl", "cl_gain")
    ],
    *[
        c
        for suf in ("", "_real", "_dist")
        for c in (
            Case(f"exp_s1_normal{suf}", "Table I, Fig. 13", twin_of=f"exp_s1_additive_none{suf}"),
            Case(f"exp_s1_additive_none{suf}", "Table I, Fig. 13"),
            Case(f"exp_s1_additive_clgain{suf}", "Table I, Fig. 13"),
            Case(f"exp_s1_add_unstable_clgain{suf}", "Table I, Fig. 13"),
        )
    ],
    Case("exp_s2_normal", "Figs. 14-15", twin_of="exp_s2_add_unstable_clgain"),
    Case("exp_s2_add_unstable_clgain", "Figs. 15-16"),
]

METRICS = [
    "modified_restoration",
    "restoration",
    "time_to_recover",
    "recovered",
    "min_index",
    "mean_index_window",
    "restoration_window",
    "false_alarm_rate",
    "diverged",
    "diverged_time",
]
# An attack-free case reports these (no false-alarm rate: its table cell is "-"); those measured
# against the twin are 0 by definition, the others are the kernel's.
TWIN_METRICS = [m for m in METRICS if m != "false_alarm_rate"]


def load_cases(quick: bool):
    """Load every case's Scenario (quick: horizons cut, see :func:`_quick_scenario`)."""
    import jaxtvfc

    out = {}
    for c in CASES:
        path = SWEEPS / f"{c.name}.toml"
        sc = jaxtvfc.load_scenario(path)
        out[c.name] = _quick_scenario(sc) if quick else sc
    return out


def _quick_scenario(sc):
    """Smoke-test horizons: keep every case and file, shorten the runs (attack windows kept)."""
    cfg = sc.config
    dur = 42.0 if cfg.dim == 2 else 25.0
    if cfg.dt < 0.005:  # realism layer: the 1/600 s base step is the expensive one
        dur = 17.0
    return sc._replace(config=cfg.replace(duration=min(cfg.duration, dur)))


# ----------------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------------


def mc_stats(x) -> dict:
    """Mean, 95 % Student-t interval of the mean (:func:`jaxtvfc.tables.mean_interval`, the one rule
    of every table) and 2.5/97.5 % spread over the finite seeds; one seed: the interval is the mean."""
    from jaxtvfc.tables import mean_interval

    x = np.asarray(x, dtype=float).reshape(-1)
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return dict(n=0, mean=np.nan, ci_lo=np.nan, ci_hi=np.nan, p2_5=np.nan, p97_5=np.nan)
    m, lo, hi = mean_interval(x) if n > 1 else (x[0],) * 3
    return dict(n=n, mean=float(m), ci_lo=float(lo), ci_hi=float(hi),
                p2_5=float(np.percentile(x, 2.5)), p97_5=float(np.percentile(x, 97.5)))


def fmt_ci(st: dict, scale: int | float = 1.0, digits: int = 3) -> str:
    """``mean [lo, hi]`` (just ``mean`` for one seed)."""
    if st["n"] == 0 or not np.isfinite(st["mean"]):
        return "n/a"
    f = f"{{:.{digits}g}}"
    if st["n"] == 1 or st["ci_hi"] - st["ci_lo"] < 1e-12 * max(1.0, abs(st["mean"])):
        return f.format(st["mean"] * scale)
    return f"{f.format(st['mean'] * scale)} [{f.format(st['ci_lo'] * scale)}, {f.format(st['ci_hi'] * scale)}]"


def metric_table(results: dict) -> list[dict]:
    """Long table: case x metric -> Monte Carlo statistics (plus per-agent detection delays)."""
    rows = []
    for c in CASES:
        r = results[c.name]
        s = r["summary"]
        items = [(m, s[m]) for m in METRICS if m in s]
        if "detection_delay" in s:
            for i in range(s["detection_delay"].shape[1]):
                if np.any(s["detected"][:, i]):
                    d = np.where(s["detected"][:, i], s["detection_delay"][:, i], np.nan)
                    items.append((f"detection_delay_{i + 1}", d))
        for m, v in items:
            rows.append(dict(case=c.name, figure=c.figure, metric=m, **mc_stats(v)))
    return rows


# ----------------------------------------------------------------------------------------------
# Derived quantities used by the claims (also imported by tests/test_paper.py)
# ----------------------------------------------------------------------------------------------


def window_mask(t, t0, t1):
    """Boolean mask of ``t0 <= t < t1``."""
    return (t >= t0) & (t < t1)


def xi_growth_rate(traj: dict, agent: int, t_onset: float, lo: float = 1e-1, hi: float = 1e5):
    r"""Least-squares slope of :math:`\log|\xi_i|` after onset, per seed.

    Fits the records after ``t_onset`` while the run has not diverged and ``lo <= |xi| <= hi``
    (above the noise floor, below the divergence bound).

    Returns:
        ``(slopes (S,), n_points (S,))`` (NaN where fewer than 4 points qualify).
    """
    t = traj["time"][0]
    xi = np.linalg.norm(traj["xi"][:, :, agent, :], axis=-1)
    slopes, counts = [], []
    for s in range(xi.shape[0]):
        ok = (t > t_onset) & ~traj["diverged"][s] & (xi[s] >= lo) & (xi[s] <= hi)
        # keep the first contiguous run of qualifying records
        idx = np.nonzero(ok)[0]
        if idx.size:
            brk = np.nonzero(np.diff(idx) > 1)[0]
            idx = idx[: brk[0] + 1] if brk.size else idx
        counts.append(idx.size)
        if idx.size < 4:
            slopes.append(np.nan)
            continue
        slopes.append(np.polyfit(t[idx], np.log(xi[s, idx]), 1)[0])
    return np.array(slopes), np.array(counts)


def kappa_recovery(traj: dict, agent: int, t_end: float, kappa_max: float, frac: float = 0.9):
    """Time after ``t_end`` until agent's kappa_g is back above ``frac * kappa_max`` (per seed)."""
    t = traj["time"][0]
    k = traj["kappa_g"][:, :, agent]
    out = []
    for s in range(k.shape[0]):
        idx = np.nonzero((t >= t_end) & (k[s] >= frac * kappa_max))[0]
        out.append(t[idx[0]] - t_end if idx.size else np.inf)
    return np.array(out)
