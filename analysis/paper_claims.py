"""The claims of the paper checked against a ``jaxtvfc paper`` run (:mod:`jaxtvfc.analysis.paper`).

:data:`CLAIMS` is the registry: one :class:`Claim` per result claim of the paper, in report order,
each a measure over this run's :class:`Evidence` (scenarios, results, the unstable growth fit),
the report's "ours" template and a verdict rule (:func:`rule`, :func:`fixed`). Every number is
computed from the run; the only literals are the paper's statements.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np


from jaxtvfc.analysis.paper_cases import TABLE1_ROWS, fmt_ci, kappa_recovery, mc_stats, window_mask, xi_growth_rate
from jaxtvfc.analysis.paper_report import READINGS


# ----------------------------------------------------------------------------------------------
# Claims
# ----------------------------------------------------------------------------------------------


def growth_fit(scenarios, results) -> dict:
    """Fitted d log|xi_4|/dt after the unstable onset (mode none) vs sigma (kappa_g c_a - 1)."""
    name = "sim_res_unstable_none"
    p = scenarios[name].params
    i = 3
    pred = float(p.sigma[i, 0, 0]) * (float(p.kappa_g[i]) * float(p.attack_ca[i]) - 1.0)
    tr = results[name]["traj"]
    slopes, counts = xi_growth_rate(tr, i, float(p.attack_t_start[i]))
    ok = np.isfinite(slopes)
    xi = np.linalg.norm(tr["xi"][0, :, i, :], axis=-1)
    t = tr["time"][0]
    cross = np.nonzero((t > float(p.attack_t_start[i])) & (xi >= 1.0))[0]
    t_ref = float(t[cross[0]]) if cross.size else float(p.attack_t_start[i]) + 2.0
    st = mc_stats(slopes[ok])
    return dict(predicted=pred, slopes=slopes, mean=st["mean"], stats=st, n=int(ok.sum()),
                points=counts, t_ref=t_ref, xi_ref=1.0, rel_err=abs(st["mean"] - pred) / pred)


def _tr(results, name):
    return results[name]["traj"]


def _mean_over(tr, key, t0, t1, agent=None):
    t = tr["time"][0]
    m = window_mask(t, t0, t1)
    y = tr[key][:, m] if agent is None else tr[key][:, m, agent]
    return y


@dataclasses.dataclass(frozen=True)
class Evidence:
    """What a claim's measure reads: the scenarios and results of this run, and the growth fit."""

    scenarios: dict
    results: dict
    fit: dict

    @property
    def dur(self) -> float:
        """Duration of the simulation cases (Figs. 3-4, 9-12)."""
        return self.scenarios["sim_fig3a_no_attack"].config.duration

    def traj(self, case: str) -> dict:
        return self.results[case]["traj"]

    def summary(self, case: str) -> dict:
        return self.results[case]["summary"]

    def over(self, case: str, key: str, t0: float, t1: float, agent=None):
        """Recorded ``key`` of ``case`` on ``t0 <= t < t1``, ``(S, T')`` (or one agent's)."""
        return _mean_over(self.traj(case), key, t0, t1, agent)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One result claim of the paper, checked against this run.

    Attributes:
        id: ``C1`` ... (the report's order is the registry's).
        figure: where the paper makes it.
        statement: the paper's statement.
        measure: :class:`Evidence` -> our numbers, by name.
        ours: the report's "ours" column, a ``str.format`` template over the numbers.
        verdict: the numbers -> ``"supported"``, ``"partly"`` or ``"contradicted"`` (:func:`rule`,
            :func:`fixed`).
        note: why we disagree (shown for verdicts other than supported), a template like ``ours``.
    """

    id: str
    figure: str
    statement: str
    measure: Callable[[Evidence], dict]
    ours: str
    verdict: Callable[[dict], str]
    note: str = ""

    def check(self, ev: Evidence) -> dict:
        """``{id, figure, claim, ours, verdict, note}`` of this run."""
        v = self.measure(ev)
        return dict(id=self.id, figure=self.figure, claim=self.statement, ours=self.ours.format(**v),
                    verdict=self.verdict(v), note=self.note.format(**v))


CLAIMS: list[Claim] = []
"""The registry: every result claim of the paper, in report order (:func:`claim` adds one)."""


def rule(test: Callable[[dict], bool], yes: str = "supported", no: str = "partly") -> Callable[[dict], str]:
    """Verdict ``yes`` where ``test(numbers)`` holds, else ``no``."""
    return lambda v: yes if test(v) else no


def fixed(verdict: str) -> Callable[[dict], str]:
    """The same verdict whatever the numbers (a claim the model cannot reproduce, or only in part)."""
    return lambda v: verdict


def claim(cid: str, figure: str, statement: str, *, ours: str, verdict: Callable[[dict], str], note: str = ""):
    """Register the decorated ``measure`` as claim ``cid`` of :data:`CLAIMS`."""
    def register(measure: Callable[[Evidence], dict]):
        assert cid not in {c.id for c in CLAIMS}, cid
        CLAIMS.append(Claim(cid, figure, statement, measure, ours, verdict, note))
        return measure
    return register


def claims(scenarios, results, fit=None) -> list[dict]:
    """Every claim of :data:`CLAIMS` with the number that supports or contradicts it."""
    ev = Evidence(scenarios, results, fit or growth_fit(scenarios, results))
    return [c.check(ev) for c in CLAIMS]


_OTHERS = [a for a in range(6) if a not in (0, 3)]  # the unattacked agents of Figs. 9-12


@claim("C1", "Fig. 3a", "Without attack the index converges to one (Sec. III-D).",
       ours="min I over [2, {dur:.0f}] s = {min_index:.5f}; mean gap 1 - I = {gap:.2e} (the O(dt) hold bias, NOTES 11)",
       verdict=rule(lambda v: v["min_index"] > 0.99, no="contradicted"))
def _c1(ev: Evidence) -> dict:
    y = ev.over("sim_fig3a_no_attack", "index", 2.0, ev.dur)
    return dict(dur=ev.dur, min_index=y.min(), gap=np.mean(1 - y))


@claim("C2", "Fig. 3b", "Under the hybrid attack on agent 1 the index decreases far from one after t_a1 = 15 s; agent 1's neighbours also leave the formation.",
       ours="min I after 15 s = {min_index:.3f}; mean I over [15, {dur:.0f}] s = {mean_index:.3f}",
       verdict=rule(lambda v: v["min_index"] < 0.8))
def _c2(ev: Evidence) -> dict:
    y = ev.over("sim_fig3b_hybrid1", "index", 15.0, ev.dur)
    return dict(dur=ev.dur, min_index=y.min(), mean_index=y.mean())


@claim("C3", "Fig. 4 left", "A constant additive bias lowers the index to a level without time dependence; under the hybrid attack the index varies with the formation and trajectory.",
       ours="std of I over [{lo:.0f}, {hi:.0f}] s (formation held): additive {std_add:.2e} (level {level_add:.3f}), "
            "hybrid {std_hyb:.2e} (range {min_hyb:.3f}-{max_hyb:.3f})",
       verdict=rule(lambda v: v["std_hyb"] > 5 * v["std_add"]))
def _c3(ev: Evidence) -> dict:
    lo, hi = min(47.0, ev.dur - 8.0), ev.dur
    ya = ev.over("sim_fig4l_additive1", "index", lo, hi)
    yh = ev.over("sim_fig3b_hybrid1", "index", lo, hi)
    return dict(lo=lo, hi=hi, std_add=ya.std(), level_add=ya.mean(), std_hyb=yh.std(), min_hyb=yh.min(),
                max_hyb=yh.max())


@claim("C4", "Fig. 4 right", "Attacks on several agents (1 and 4) degrade the index more than one attack.",
       ours="mean I over [25, {dur:.0f}] s: agent 1 additive only {one:.3f}; + agent 4 hybrid {two:.3f}",
       verdict=rule(lambda v: v["two"] < v["one"], no="contradicted"))
def _c4(ev: Evidence) -> dict:
    return dict(dur=ev.dur, one=ev.over("sim_fig4l_additive1", "index", 25.0, ev.dur).mean(),
                two=ev.over("sim_fig4r_add1_hybrid4", "index", 25.0, ev.dur).mean())


@claim("C5", "Fig. 4 right, Sec. III-D", "The unstable attack makes the index oscillate (constant switching between local and global tracking).",
       ours="no oscillation: |xi_4| grows exponentially at {rate:.4g} /s (fit over {n} seeds; "
            "theory sigma (kappa_g c_a - 1) = {predicted:.4g} /s, rel. error {rel_err_pct:.2f} %); "
            "the deterministic Fig. 4 run diverges (|x~| > 1e6 m) at t = {t_diverged:.2f} s; "
            "mode none Figs. 9-12 runs diverge in {diverged_pct:.0f} % of seeds",
       verdict=fixed("contradicted"),
       note="The paper's own Lyapunov derivative V' = (kappa_g c_a - 1) xi^T xi > 0 gives exponential growth, not oscillation (NOTES 1). "
            "The fitted rate at dt = 0.01 s sits a few per cent below sigma (kappa_g c_a - 1) because the command is held over the step "
            "(an O(dt) effect: sigma (kappa_g c_a - 1) dt = 0.09); tests/test_paper.py repeats the fit at dt = 2 ms and finds it within 2 %.")
def _c5(ev: Evidence) -> dict:
    fit = ev.fit
    return dict(rate=fit["mean"], n=fit["n"], predicted=fit["predicted"], rel_err_pct=100 * fit["rel_err"],
                t_diverged=float(ev.summary("sim_fig4r_add1_unstable4")["diverged_time"][0]),
                diverged_pct=100 * np.mean(ev.summary("sim_res_unstable_none")["diverged"]))


@claim("C6", "Fig. 9", "The CL recovery approach keeps the index at a constantly high level during the attacks.",
       ours="min I over [15, 40] s (mean over seeds of the per-seed minimum): cl {cl:.4f} vs none {none:.4f}",
       verdict=rule(lambda v: v["cl"] > 0.95))
def _c6(ev: Evidence) -> dict:
    return dict(cl=ev.over("sim_res_unstable_cl", "index", 15.0, 40.0).min(axis=1).mean(),
                none=ev.over("sim_res_unstable_none", "index", 15.0, 40.0).min(axis=1).mean())


@claim("C7", "Fig. 9", "With CL recovery the index never closely approaches one, even without attacks, because the estimate is less accurate than external positioning.",
       ours="mean I over [2, 15) s (no attack yet): cl {cl:.5f}, none {none:.5f}",
       verdict=rule(lambda v: v["cl"] > 0.99, yes="not reproduced under our reading", no="supported"),
       note="Our reading accepts the GPS whenever it is healthy, so the estimate is the GPS-fused EIF estimate (error ~ 5e-4 m) "
            "and the index is ~1; the paper's lower level is not reproduced. The reading never tested the paper's explanation "
            "(an estimate less accurate than external positioning, e.g. CL without GPS), so this is not a contradiction.")
def _c7(ev: Evidence) -> dict:
    return dict(cl=ev.over("sim_res_unstable_cl", "index", 2.0, 15.0).mean(),
                none=ev.over("sim_res_unstable_none", "index", 2.0, 15.0).mean())


@claim("C8", "Fig. 10", "D_KL of agents 1 and 4 jumps drastically above the threshold when they are attacked.",
       ours="median D_KL: agent 1 in [15, 30) s {kl1:.3g}, agent 4 in [26, 40) s {kl4:.3g}; "
            "unattacked agents' max {kl_others:.3g} (chi = {chi:g}); detection delay agent 1 {delay1:.3g} s, agent 4 {delay4:.3g} s",
       verdict=rule(lambda v: v["kl1"] > v["chi"] and v["kl_others"] < v["chi"]),
       note="Unattacked agents cross chi only rarely (false-alarm rate {false_alarm_rate:.1e} in mode cl), from noise and the "
            "transients the attacks cause in their neighbours. The unstable attack starts at xi ~ 0 (Assumption 5) and is flagged as soon "
            "as c_a xi exceeds the noise-level innovation (NOTES 2).")
def _c8(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl"
    ko = np.concatenate([ev.over(case, "kl", 0.0, ev.dur, a) for a in _OTHERS])
    dd = ev.summary(case)
    d1 = np.where(dd["detected"][:, 0], dd["detection_delay"][:, 0], np.nan)
    d4 = np.where(dd["detected"][:, 3], dd["detection_delay"][:, 3], np.nan)
    return dict(kl1=np.median(ev.over(case, "kl", 15.0, 30.0, 0)), kl4=np.median(ev.over(case, "kl", 26.0, 40.0, 3)),
                kl_others=ko.max(), chi=float(ev.scenarios[case].params.chi), delay1=np.nanmean(d1),
                delay4=np.nanmean(d4), false_alarm_rate=np.mean(dd["false_alarm_rate"]))


@claim("C9", "Fig. 11", "The GPS quality beta decreases when an agent is under attack.",
       ours="mean beta: agent 1 in [15, 30) s {beta1:.3f}, agent 4 in [27, 40) s {beta4:.3f}; unattacked agents' mean {beta_others:.3f}",
       verdict=rule(lambda v: v["beta1"] < 0.2 and v["beta_others"] > 0.8))
def _c9(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    bo = np.concatenate([ev.over(case, "beta", 0.0, ev.dur, a) for a in _OTHERS])
    return dict(beta1=ev.over(case, "beta", 15.0, 30.0, 0).mean(), beta4=ev.over(case, "beta", 27.0, 40.0, 3).mean(),
                beta_others=bo.mean())


@claim("C10", "Fig. 12", "kappa_g of the attacked agents decreases to zero while the normal agents keep their own value.",
       ours="max kappa_g1 over [20, 30) s {kappa1:.3g}; max kappa_g4 over [32, 40) s {kappa4:.3g}; "
            "min kappa_g of unattacked agents {kappa_others:.4g} = {kappa_others_pct:.1f} % of the bound {kappa_max:g}",
       verdict=rule(lambda v: v["kappa1"] < 0.05 and v["kappa_others"] >= 0.9 * v["kappa_max"]))
def _c10(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    kmax = float(ev.scenarios[case].params.kappa_g_max)
    go = np.stack([ev.over(case, "kappa_g", 0.0, ev.dur, a).min(axis=1) for a in _OTHERS]).min(axis=0)
    return dict(kappa1=ev.over(case, "kappa_g", 20.0, 30.0, 0).max(axis=1).max(),
                kappa4=ev.over(case, "kappa_g", 32.0, 40.0, 3).max(axis=1).max(),
                kappa_others=go.min(), kappa_others_pct=100 * go.min() / kmax, kappa_max=kmax)


@claim("C11", "Fig. 12", "After the attacks are removed (30 s and 40 s), kappa_g1 and kappa_g4 recover to their original value.",
       ours="time back to 90 % of the bound after the attack ends: agent 1 {mean1:.3g} s (max {max1:.3g}), agent 4 {mean4:.3g} s (max {max4:.3g})",
       verdict=rule(lambda v: v["all_recovered"]))
def _c11(ev: Evidence) -> dict:
    case = "sim_res_unstable_cl_gain"
    p = ev.scenarios[case].params
    kmax = float(p.kappa_g_max)
    r1 = kappa_recovery(ev.traj(case), 0, float(p.attack_t_end[0]), kmax)
    r4 = kappa_recovery(ev.traj(case), 3, float(p.attack_t_end[3]), kmax)
    return dict(mean1=np.mean(r1), max1=np.max(r1), mean4=np.mean(r4), max4=np.max(r4),
                all_recovered=bool(np.all(np.isfinite(r1)) and np.all(np.isfinite(r4))))


@claim("C12", "Sec. IV-C, Fig. 9", "With a very small kappa_g the network stays stable even under the unstable attack (resilient operation).",
       ours="diverged runs: none {none_pct:.0f} %, cl {cl_pct:.0f} %, cl_gain {cl_gain_pct:.0f} %; max |xi_4| in cl_gain {xi_max:.3g}",
       verdict=rule(lambda v: v["cl_gain"] == 0 and v["cl"] == 0),
       note="In cl/cl_gain the diverging GPS is rejected once D_KL > chi, so the loop no longer sees c_a xi.")
def _c12(ev: Evidence) -> dict:
    frac = {m: np.mean(ev.summary(f"sim_res_unstable_{m}")["diverged"]) for m in ("none", "cl", "cl_gain")}
    xi_max = np.linalg.norm(ev.traj("sim_res_unstable_cl_gain")["xi"][:, :, 3, :], axis=-1).max()
    return dict(**frac, **{f"{m}_pct": 100 * f for m, f in frac.items()}, xi_max=xi_max)


def _table1_rbar(ev: Evidence) -> dict:
    """Mean Rbar_s^exp in percent of every Table I case (every reading), keyed by case name."""
    return {k: 100 * mc_stats(ev.summary(k)["modified_restoration"])["mean"]
            for k in [b + s for b, _, _ in TABLE1_ROWS for s, _ in READINGS]}


@claim("C13", "Table I", "Resilient operation lowers Rbar_s^exp (23.78 % without, 8.48 % with, Scenario 1).",
       ours="ours (realism off / on): without RO {exp_s1_additive_none:.3g} % / {exp_s1_additive_none_real:.3g} %; "
            "with RO {exp_s1_additive_clgain:.3g} % / {exp_s1_additive_clgain_real:.3g} %",
       verdict=rule(lambda v: v["exp_s1_additive_clgain"] < v["exp_s1_additive_none"] / 2),
       note="Direction reproduced; magnitudes differ (see the Table I discussion).")
def _c13(ev: Evidence) -> dict:
    return _table1_rbar(ev)


@claim("C14", "Table I", "Adding the unstable attack on agent 4 changes Rbar_s^exp with RO only slightly (8.99 % vs 8.48 %).",
       ours="ours: {exp_s1_add_unstable_clgain:.3g} % vs {exp_s1_additive_clgain:.3g} % (off); "
            "{exp_s1_add_unstable_clgain_real:.3g} % vs {exp_s1_additive_clgain_real:.3g} % (on); criterion: "
            "'slightly' = the two RO rows (realism off) differ by less than max(2 percentage points, half the additive RO row)",
       verdict=rule(lambda v: abs(v["exp_s1_add_unstable_clgain"] - v["exp_s1_additive_clgain"])
                    < max(2.0, 0.5 * v["exp_s1_additive_clgain"])))
def _c14(ev: Evidence) -> dict:
    return _table1_rbar(ev)


@claim("C15", "Sec. V-A, Table I caption", "Without attack the index stays around 0.985 (int_15^40 Nor = 24.61).",
       ours="mean Nor over [15, 40] s: {off:.4f} (realism off), {on:.4f} (on), {dist:.4f} (velocity disturbance); "
            "integral {off_int:.3f} / {on_int:.3f} / {dist_int:.3f}",
       verdict=fixed("partly"),
       note="The ideal double integrator tracks almost exactly; the quadrotors' 1.5 % loss is not modelled except through the "
            "realism layer, and by the `_dist` cases, whose velocity-channel disturbance was fitted to this level (so their "
            "agreement is by construction, not a prediction).")
def _c15(ev: Evidence) -> dict:
    nor = {}
    for suf, key in (("", "off"), ("_real", "on"), ("_dist", "dist")):
        sc = ev.scenarios["exp_s1_normal" + suf]
        W = sc.params.window
        w_len, w_eff = float(W[1] - W[0]), min(float(W[1]), sc.config.duration) - float(W[0])
        nor[key + "_int"] = float(np.mean(ev.summary("exp_s1_normal" + suf)["mean_index_window"])) * w_len
        nor[key] = nor[key + "_int"] / w_eff
    return nor


@claim("C16", "Sec. V-A, Fig. 13", "With the additional unstable attack and RO the index stays above 0.85 and keeps increasing.",
       ours="min I after 20 s {min_index:.3f}; slope of mean I over the second half of [20, end] {slope:.2e} /s",
       verdict=rule(lambda v: v["min_index"] > 0.85 and v["slope"] > 0))
def _c16(ev: Evidence) -> dict:
    case = "exp_s1_add_unstable_clgain"
    end = ev.scenarios[case].config.duration
    tr = ev.traj(case)
    y = ev.over(case, "index", 20.0, end)
    t = tr["time"][0][window_mask(tr["time"][0], 20.0, end)]
    half = t >= t[0] + 0.5 * (t[-1] - t[0])
    return dict(min_index=y.min(), slope=np.polyfit(t[half], y.mean(axis=0)[half], 1)[0])


@claim("C17", "Sec. V-B, Fig. 15", "Scenario 2: the attack-free index varies around 0.9; under the additive + unstable attacks with RO it degrades only slightly.",
       ours="attack-free mean I over the window {nor:.4f}; Rbar_s^exp with RO {rbar} %",
       verdict=fixed("partly"),
       note="The index level differs (ideal tracking), the small degradation is reproduced.")
def _c17(ev: Evidence) -> dict:
    sc2 = ev.scenarios["exp_s2_normal"]
    W2 = sc2.params.window
    nor = float(np.mean(ev.summary("exp_s2_normal")["mean_index_window"])) * float(W2[1] - W2[0]) / (
        min(float(W2[1]), sc2.config.duration) - float(W2[0]))
    return dict(nor=nor, rbar=fmt_ci(mc_stats(ev.summary("exp_s2_add_unstable_clgain")["modified_restoration"]), 100))


@claim("C18", "Fig. 16", "Scenario 2: the attacked agents' kappa_g decrease (0 <= kappa_g <= 0.4).",
       ours="max kappa_g1 after 20 s {kappa1:.3g} (bound {kappa_max:g})",
       verdict=rule(lambda v: v["kappa1"] < 0.1 * v["kappa_max"]))
def _c18(ev: Evidence) -> dict:
    case = "exp_s2_add_unstable_clgain"
    return dict(kappa1=ev.over(case, "kappa_g", 20.0, ev.scenarios[case].config.duration, 0).max(axis=1).max(),
                kappa_max=float(ev.scenarios[case].params.kappa_g_max))


@claim("C19", "Sec. III-C", "If the system becomes unstable, the index goes to zero.",
       ours="last index before the divergence bound: {last:.3g} (afterwards the run is frozen and scored 0)",
       verdict=rule(lambda v: v["last"] < 0.1),
       note="NOTES 3: the local errors of the neighbours grow with the diverging agent, so the ratio need not reach 0 before the bound.")
def _c19(ev: Evidence) -> dict:
    tr = ev.traj("sim_fig4r_add1_unstable4")
    return dict(last=tr["index"][0][~tr["diverged"][0]][-1])
