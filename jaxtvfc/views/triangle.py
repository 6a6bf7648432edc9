r"""The resilience triangle of one scenario (host side; ``jaxtvfc triangle``), drawn in the shipped
style (:mod:`jaxtvfc.views.style`).

:func:`triangle`: Bruneau's resilience triangle of one scenario: the performance index over
time with the attack windows and the attack-free twin; the light loss area is exactly the
reported :math:`R_s = \int_{t_a}^{t_r}(1 - I)\,dt` (``eq:def:RS``): per draw the loss
:math:`1 - I` on the steps the metric integrates (from :math:`t_a` to the last step below the
twin's index minus ``recover_eps``, ``jaxtvfc.metrics``), averaged over draws and drawn as steps
``[t_k, t_k + dt)`` from 1 down, so its area is the mean of the draws' :math:`R_s` (recorded
every step) and it ends at :math:`t_r = t_{last} + dt`, the drawn line; the dark area inside it
is the attack-attributable part :math:`\int (I_{ref} - I)\,dt` on the same steps (what the
attack cost beyond the attack-free run's own shortfall). With ``seeds=K`` both end at the
latest draw's :math:`t_r`, which the line marks.
"""

from __future__ import annotations

from typing import Optional

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from jaxtvfc.views.style import agent_color, styled, wrap

__all__ = ["loss_profile", "triangle"]


def loss_profile(traj: dict, summ: dict, recover_eps: float, dt: float):
    """Per-draw loss on the steps ``restoration`` integrates, and the mean over draws.

    The metric (``jaxtvfc.metrics``) adds ``(1 - I_k) dt`` for every step ``k`` with
    ``t_k >= t_a`` up to the last step with ``I_k < I_ref,k - recover_eps``; with a trajectory
    recorded every step, ``loss.sum(axis=1) * dt`` is each draw's ``restoration``.

    Returns:
        ``(loss (K, T), mean loss (T,))``.
    """
    t = traj["time"][0]
    index, ref = traj["index"], traj["index_ref"]
    t_a = np.asarray(summ["attack_onset"], float)[:, None]
    after = t[None, :] >= t_a - 1e-9 * max(dt, 1.0)
    unrec = after & (index < ref - recover_eps)
    last = np.where(unrec.any(axis=1), unrec.shape[1] - 1 - np.argmax(unrec[:, ::-1], axis=1), -1)
    upto = np.arange(index.shape[1])[None, :] <= last[:, None]
    loss = np.where(after & upto, 1.0 - index, 0.0)
    return loss, loss.mean(axis=0)


def _draws(scenario, seeds: Optional[int], seed: int, every: int) -> tuple[dict, dict]:
    """The trajectories and summaries of the triangle's draws, each with a leading draw axis: one
    run with key ``jr.key(seed)`` (``seeds=None``), else ``seeds`` draws of a sweep's keys."""
    import jax
    import jax.random as jr

    import jaxtvfc
    from jaxtvfc import engine
    from jaxtvfc.noise import draw_key

    if seeds is None:
        res = jax.device_get(jaxtvfc.simulate(scenario, jr.key(seed), record_every=every))
        traj = {k: np.asarray(v)[None] for k, v in res.trajectory._asdict().items()}
        summ = {k: np.asarray(v)[None] for k, v in res.summary._asdict().items()}
    else:
        keys = draw_key(jr.key(seed), np.arange(int(seeds)))  # the one key rule: a sweep's draws d = 0..K-1
        res = engine.run_batch(scenario.config, engine.broadcast_params(scenario.params, int(seeds)), keys,
                               record_every=every)
        assert res.trajectory is not None  # record_every >= 1
        traj = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
        summ = {k: np.asarray(v) for k, v in res.summary._asdict().items()}
    return traj, summ


def _mark_times(ax, t, t_a: float, t_r_line: float, K: int, recovered: float) -> None:
    """Label the lines at :math:`t_a` and :math:`t_r` (the latter lower where the two are close)."""
    inside = ("data", "axes fraction")
    close_lines = abs(t_r_line - t_a) < 0.08 * (t[-1] - t[0])
    ax.annotate("$t_a$", (t_a, 0.985), xycoords=inside, xytext=(-2, 0), textcoords="offset points",
                ha="right", va="top", fontsize=7)
    right = t_r_line < t[0] + 0.8 * (t[-1] - t[0])
    tr_text = "$t_r$" + (f" (latest of {K} draws)" if K > 1 else "") + ("" if recovered >= 0.5 else " (not recovered)")
    ax.annotate(tr_text, (t_r_line, 0.985 if not close_lines else 0.9),
                xycoords=inside, xytext=(2 if right else -2, 0), textcoords="offset points",
                ha="left" if right else "right", va="top", fontsize=7)


def _loss_areas(ax, t, on, loss, mean, ref_mean, dt_rec: float, R_s: float, attributable: float, K: int) -> None:
    """The loss area (steps ``[t_k, t_k + dt)`` from 1 down) and the attack-attributable area inside it."""
    if on.any():
        idx = np.nonzero(on)[0]
        ks = np.arange(idx[0], idx[-1] + 1)
        te = np.append(t[ks], t[ks[-1]] + dt_rec)  # rectangle k spans [t_k, t_k + dt)
        top = 1.0 - np.append(loss[ks], loss[ks[-1]])
        ax.fill_between(te, top, 1.0, step="post", color="C3", alpha=0.25, lw=0,
                        label=f"loss area $R_s$ = {R_s:.3g} s" + (" (mean of draws)" if K > 1 else ""))
        low = np.append(mean[ks], mean[ks[-1]])
        high = np.append(ref_mean[ks], ref_mean[ks[-1]])
        ax.fill_between(te, low, np.maximum(high, low), step="post", color="C3", alpha=0.6, lw=0,
                        label=r"attack-attributable $\int (I_{ref} - I)\,dt$" + f" = {attributable:.3g} s")


@styled
def triangle(scenario, *, seeds: Optional[int] = None, seed: Optional[int] = None,
             record_every: Optional[int] = None, figsize: Optional[tuple[float, float]] = None) -> Figure:
    r"""The resilience triangle of one scenario (see the module docstring).

    Args:
        scenario: a :class:`~jaxtvfc.scenario.Scenario`.
        seeds: None: one run with key ``jr.key(seed)`` (as ``jaxtvfc run``); K: K draws with keys
            ``draw_key(jr.key(seed), d)`` (:func:`jaxtvfc.noise.draw_key`, a sweep's draws), drawn as the mean and a 5-95 % band.
        seed: noise seed (default the scenario's).
        record_every: trajectory decimation (default 1: every step, so that the drawn area is
            the reported :math:`R_s`; coarser records draw it to within one record's width).
        figsize: (width, height) in inches (default 4.8 x 3.4, the legend below the axis).

    Returns:
        the Figure (one axis).
    """
    cfg, p = scenario.config, scenario.params
    every = int(record_every or 1)
    traj, summ = _draws(scenario, seeds, scenario.seed if seed is None else int(seed), every)
    t = traj["time"][0]
    index, ref = traj["index"], traj["index_ref"]
    K = index.shape[0]
    mean, ref_mean = index.mean(0), ref.mean(0)
    t_a = float(np.mean(summ["attack_onset"]))
    t_r = t_a + float(np.mean(summ["time_to_recover"]))
    R_s = float(np.mean(summ["restoration"]))
    recovered = float(np.mean(summ["recovered"]))

    per_loss, loss = loss_profile(traj, summ, float(p.recover_eps), cfg.dt * every)
    gap = np.where(per_loss > 0, ref - index, 0.0) if K == 1 else np.where(per_loss != 0, ref - index, 0.0)
    # The steps the metric integrates (t_a <= t_k <= t_last), drawn as rectangles [t_k, t_k + dt):
    # the area is exactly the sum, from t_a to t_r = t_last + dt (jaxtvfc.metrics), the drawn line.
    on = (per_loss != 0).any(axis=0) | (loss > 0)
    attributable = float(np.mean(gap.sum(axis=1))) * cfg.dt * every
    if K > 1:  # every draw has its own t_r: the areas end at the latest one, and so does its line
        t_r_line = t_a + float(np.max(summ["time_to_recover"]))
    else:
        t_r_line = t_r

    fig, ax = plt.subplots(figsize=figsize or (4.8, 3.6), layout="constrained")
    for i in np.nonzero(np.asarray(p.attack_on) > 0)[0]:
        t0, t1 = float(max(p.attack_t_start[i], t[0])), float(min(p.attack_t_end[i], cfg.duration))
        if t1 > t0:
            ax.axvspan(t0, t1, color=agent_color(int(i)), alpha=0.1, lw=0, label=f"attack on {i + 1}")
    if K > 1:
        lo, hi = np.percentile(index, [5, 95], axis=0)
        ax.fill_between(t, lo, hi, color="C0", alpha=0.25, lw=0, label=f"5-95 % band over {K} draws")
    ax.plot(t, mean, color="C0", lw=1.1, label="index $I$" + (f" (mean of {K} draws)" if K > 1 else ""))
    ax.plot(t, ref_mean, color="0.35", lw=0.8, ls="--", label="attack-free twin $I_{ref}$")
    ax.axhline(1.0, color="0.5", lw=0.5)  # R_s integrates 1 - I (eq:def:RS): the area hangs from I = 1
    _loss_areas(ax, t, on, loss, mean, ref_mean, cfg.dt * every, R_s, attributable, K)
    after = t >= t_a
    k = int(np.argmin(np.where(after, mean, np.inf))) if after.any() else int(np.argmin(mean))
    ax.plot([t[k]], [mean[k]], "v", color="C3", ms=5, zorder=5, label=f"min $I$ = {mean[k]:.3g} at {t[k]:.3g} s")
    ax.axvline(t_a, color="k", lw=0.8, ls=":")
    ax.axvline(t_r_line, color="k", lw=0.8, ls="-.")
    ymin = float(min(np.min(index), np.min(1.0 - loss)))
    span = 1.0 - ymin + 0.02
    ax.set_xlim(float(t[0]), float(t[-1]))
    ax.set_ylim(max(-0.02, ymin - 0.08 * span), 1.0 + 0.16 * span)
    _mark_times(ax, t, t_a, t_r_line, K, recovered)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("performance index $I$")
    width = fig.get_size_inches()[0]
    ax.set_title(wrap(f"resilience triangle: {scenario.name} ($t_a$ = {t_a:.3g} s, $t_r$ = {t_r:.3g} s"
                      + (f", mean of {K} draws" if K > 1 else "") + ")", width, 7.0), fontsize=7)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, fontsize=6, frameon=False)
    return fig
