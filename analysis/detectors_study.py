"""Detectors x attacks: ROC curves, detection delays and restoration under ``cl_gain``.

Reproduce (a few minutes on 2 cores; writes ``results/detectors/``)::

    python -m jaxtvfc.analysis.detectors_study --out results/detectors

The study runs on the batch engine directly (:func:`jaxtvfc.engine.run`, independent
noise per variant): the sweep layer (``jaxtvfc sweep``) was still being built when it was written.
The scenarios are the specs in ``sweeps/detectors/`` (``base.toml`` + the grids below, which the
spec files restate for the sweep layer), read through the package data
(:func:`jaxtvfc.io.sweeps_dir`: the checkout's ``sweeps/`` or an installed wheel's
``jaxtvfc/data/``). Importing the module changes nothing; :func:`main` turns on float64.

* **ROC** (mode ``none``, no twin, 10 s, agent 1 attacked from 3 s): for each detector a threshold
  grid (the chi-square quantiles of ``ALPHAS``, their KL equivalents, CUSUM thresholds ``CUSUM_H``)
  x attack kind x magnitude x ``DRAWS`` noise draws, all in one compiled kernel per detector.
  Detection probability P_D = P(agent 1 alarmed within ``HORIZON`` s of the onset); false-alarm
  rate P_FA = alarms per agent-step of the attack-free variants (``none``: the same kernel with
  every attack number neutral), so that an attack's effect on the neighbours' innovations (they
  accelerate with the attacked agent) is not counted as a false alarm.
* **Delays**: the delay distribution at each detector's default operating point.
* **Restoration** (mode ``cl_gain``, twin on, 25 s, attack 5-15 s): restoration and
  ``modified_restoration`` driven by each detector at its default threshold.
* **False alarms with rejections active** (:func:`false_alarms`; attack-free, NIS at the design
  alphas of ``FA_ALPHAS``, ``FA_RUNS`` independent 10 s runs): the measured alarm rate with
  Algorithm 1's rejection switched off (the GPS always accepted, alarms counted offline) and on
  (an alarm rejects the GPS update and the estimate falls back on the neighbours; also with the
  controller on that estimate, mode ``cl``). The interval of
  the rate is the Student t interval of the mean of the runs' rates (run-to-run spread,
  :func:`jaxtvfc.tables.mean_interval`), not a binomial one: after a rejection the cooperative
  estimate carries the neighbours' tracking error, so alarms cluster in time (reported as
  P(alarm | alarm at the step before) and as the variance of the runs' rates over the binomial one).

The wall time of a run goes to ``run_info.json`` (gitignored), never into the committed files, so a
rerun that computes the same numbers leaves ``results/detectors`` byte-identical.
"""

from __future__ import annotations

import argparse
import copy
import gzip
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import scipy.stats

import jaxtvfc
from jaxtvfc import engine

SPECS = "detectors"
"""The study's folder of the shipped scenario files (:func:`spec_dir`)."""
DETECTORS = ("kl", "nis", "nis_window", "cusum")
ALPHAS = (1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 3e-2, 1e-1)
CUSUM_H = (100.0, 60.0, 40.0, 30.0, 20.0, 14.0, 10.0, 6.0)
ATTACKS = {  # kind -> (number, magnitudes); "none" = agent 1 in its window with every number neutral (H0)
    "none": ("bias", (0.0,)),
    "additive": ("bias", (1e-3, 2e-3, 4e-3)),
    "ramp": ("rate", (0.01, 0.03, 0.1)),
    "random_walk": ("walk", (0.003, 0.01, 0.03)),
    "replay": ("delay", (0.05, 0.2, 1.0)),
    "stealthy_drift": ("stealth", (0.3, 0.6, 0.9)),
}
DRAWS = 8
ENGINE = "vmap"  # the engine the committed results/detectors were computed with (its small groups of
# short runs compile faster with it; the scalarized engine gives the same numbers up to rounding)
HORIZON = 1.0
W = 10
FA_ALPHAS = (1e-3, 1e-2, 5e-2)
FA_RUNS = 64
FA_SETTINGS = (("off", "none", False), ("on", "none", True), ("on, cl", "cl", True))  # (name, mode, rejecting)


def spec_dir() -> Path:
    """``sweeps/detectors`` of the checkout or ``jaxtvfc/data/detectors`` of an installed wheel."""
    from jaxtvfc.io import sweeps_dir

    return sweeps_dir() / SPECS


def _doc(mode: str, duration: float, twin: bool, t_on: float, t_off: float, kind: str) -> dict:
    """The study's base scenario (``base.toml``) in one mode, window and detector."""
    from jaxtvfc.io import scenario_file

    doc = jaxtvfc.scenario.read_toml(scenario_file(f"{SPECS}/base.toml"))[0]
    doc = copy.deepcopy(doc)
    doc["scenario"].update(mode=mode, duration=duration, reference_twin=twin, record_every=0,
                           attack_walk=True, replay_buffer=101, attack_stealth=True)
    doc["detector"] = dict(kind=kind, window=W)
    doc["attack"] = [dict(agent=1, kind="additive", bias=[1e-3, 0.0], t_start=t_on, t_end=t_off)]
    return doc


def _variant(base, kind: str, value: float):
    """Agent 1's attack set to one kind and magnitude (every other attack number neutral)."""
    p = base.params
    row = np.arange(base.config.n_agents) == 0
    z = lambda a: jnp.zeros_like(a)  # noqa: E731
    p = p._replace(attack_bias=z(p.attack_bias), attack_rate=z(p.attack_rate))
    vec = np.where(row[:, None], np.array([value, 0.0]), 0.0)
    one = np.where(row, value, 0.0)
    field = {"bias": ("attack_bias", vec), "rate": ("attack_rate", vec), "walk": ("attack_walk_intensity", one),
             "delay": ("attack_delay", one), "stealth": ("attack_stealth_target", one)}
    name, arr = field[ATTACKS[kind][0]]
    return p._replace(**{name: jnp.asarray(arr, p.x0.dtype)})


def _thresholds(kind: str, rho: float, n: int = 2):
    """(field, values, the alphas they stand for) of a detector's threshold grid."""
    if kind == "cusum":
        return "det_threshold", CUSUM_H, [np.nan] * len(CUSUM_H)
    if kind == "kl":  # the KL test is a NIS test with a rho-dependent threshold (detector docstring)
        return "chi", [0.5 * rho * scipy.stats.chi2.isf(a, n) + 0.5 * n * (rho - np.log1p(rho)) for a in ALPHAS], ALPHAS
    dof = n * (W if kind == "nis_window" else 1)
    return "det_threshold", [scipy.stats.chi2.isf(a, dof) for a in ALPHAS], ALPHAS


def _steady_rho(sc) -> float:
    p = sc.params
    qd = sc.config.dt**2 * float(p.Q[0, 0])
    r = float(p.R_gps[0, 0])
    post = (-qd + np.sqrt(qd * qd + 4 * qd * r)) / 2
    return (post + qd) / r


def roc(out: Path, seed: int = 0) -> list[dict]:
    rows = []
    for det in DETECTORS:
        base = jaxtvfc.scenario.build_scenario(_doc("none", 10.0, False, 3.0, 1e9, det))
        field, thr, alphas = _thresholds(det, _steady_rho(base))
        ps, meta = [], []
        for kind, (number, mags) in ATTACKS.items():
            for mag in mags:
                pv = _variant(base, kind, mag)
                for ti, t in enumerate(thr):
                    pt = pv._replace(**{field: jnp.asarray(t, pv.x0.dtype)})
                    for d in range(DRAWS):
                        ps.append(pt)
                        meta.append((kind, number, mag, ti, d))
        t0 = time.time()
        s = engine.run(base.config, engine.stack_params(ps), jr.key(seed), noise="independent", engine=ENGINE,
                       chunks=len(ps)).summary
        dt_run = time.time() - t0
        det_ok = np.asarray(s.detected)[:, 0] & (np.asarray(s.detection_delay)[:, 0] <= HORIZON)
        for i, (kind, number, mag, ti, d) in enumerate(meta):
            rows.append(dict(detector=det, attack=kind, number=number, magnitude=mag, threshold=float(thr[ti]),
                             alpha=float(alphas[ti]), draw=d, detected=bool(det_ok[i]),
                             detected_ever=bool(np.asarray(s.detected)[i, 0]),
                             delay=float(np.asarray(s.detection_delay)[i, 0]),
                             false_alarm_rate=float(np.asarray(s.false_alarm_rate)[i])))
        print(f"roc {det}: {len(ps)} variants in {dt_run:.1f} s (incl. compile)", flush=True)
    return rows


def restoration(out: Path, seed: int = 1) -> list[dict]:
    rows = []
    for det in DETECTORS:
        base = jaxtvfc.scenario.build_scenario(_doc("cl_gain", 25.0, True, 5.0, 15.0, det))
        ps, meta = [], []
        for kind, (number, mags) in ATTACKS.items():
            for mag in mags:
                if kind == "none":
                    continue
                pv = _variant(base, kind, mag)
                for d in range(DRAWS):
                    ps.append(pv)
                    meta.append((kind, mag, d))
        t0 = time.time()
        s = engine.run(base.config, engine.stack_params(ps), jr.key(seed), noise="independent", engine=ENGINE,
                       chunks=len(ps)).summary
        print(f"restoration {det}: {len(ps)} variants in {time.time() - t0:.1f} s", flush=True)
        for i, (kind, mag, d) in enumerate(meta):
            rows.append(dict(detector=det, attack=kind, magnitude=mag, draw=d,
                             restoration=float(s.restoration[i]), modified_restoration=float(s.modified_restoration[i]),
                             min_index=float(s.min_index[i]), recovered=bool(s.recovered[i]),
                             detected=bool(s.detected[i, 0]), delay=float(s.detection_delay[i, 0]),
                             false_alarm_rate=float(s.false_alarm_rate[i]), diverged=bool(s.diverged[i])))
    return rows


def false_alarms(out: Path, seed: int = 2) -> list[dict]:
    """Attack-free alarm rates of the NIS test at the design alphas, rejections off and on.

    ``off``: the GPS is accepted at every step (threshold 1e12) and an alarm is the statistic at or
    above the alpha quantile, counted offline (the H0 loop of ``tests/test_detectors.py``); ``on``:
    the threshold is the alpha quantile, an alarm rejects the update (Algorithm 1's fallback) and
    is ``~accepted``; ``on, cl``: the same with the controller flying on the fallback estimate
    (mode ``cl``). One compiled ``jit(vmap(simulate_one))`` per setting over ``len(FA_ALPHAS) x
    FA_RUNS`` runs (10 s, every step recorded), run k of every alpha on the same noise key. Per
    run: its alarms over its agent-steps, and its alarms that follow an alarm of the same agent at
    the step before.
    """
    del out
    rows = []
    keys = engine.seed_keys(seed, FA_RUNS)  # the Monte Carlo keys of jaxtvfc run (jr.split)
    for setting, mode, rejecting in FA_SETTINGS:
        doc = _doc(mode, 10.0, False, 3.0, 1e9, "nis")
        doc["attack"] = []
        for flag in ("attack_walk", "attack_stealth", "replay_buffer"):
            doc["scenario"].pop(flag, None)
        base = jaxtvfc.scenario.build_scenario(doc)
        taus = [float(scipy.stats.chi2.isf(a, base.config.dim)) for a in FA_ALPHAS]
        dtype = base.params.x0.dtype
        ps = [base.params._replace(det_threshold=jnp.asarray(t if rejecting else 1e12, dtype))
              for t in taus for _ in range(FA_RUNS)]
        K = jnp.concatenate([keys] * len(FA_ALPHAS))
        t0 = time.time()

        def one(p, k):
            tr = jaxtvfc.simulate_one(base.config, p, k, 1).trajectory
            assert tr is not None  # record_every = 1: every step recorded
            return tr.kl, tr.accepted

        stat, accepted = (np.asarray(x) for x in jax.jit(jax.vmap(one))(engine.stack_params(ps), K))
        print(f"false alarms {setting}: {len(ps)} runs in {time.time() - t0:.1f} s (incl. compile)", flush=True)
        for i in range(len(ps)):
            a, tau = FA_ALPHAS[i // FA_RUNS], taus[i // FA_RUNS]
            x = ~accepted[i] if rejecting else stat[i] >= tau  # (steps, agents)
            rows.append(dict(setting=setting, mode=mode, alpha=float(a), threshold=tau, run=i % FA_RUNS,
                             agent_steps=int(x.size), alarms=int(x.sum()), after_alarm=int((x[1:] & x[:-1]).sum()),
                             prior_alarms=int(x[:-1].sum())))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/detectors")
    args = ap.parse_args(argv)
    from jaxtvfc.resources import configure_process

    configure_process()  # one host device per core and the SIMD width, before JAX's backend starts
    jax.config.update("jax_enable_x64", True)  # the study's numbers are float64 (never at import)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    r1 = roc(out)
    r2 = restoration(out)
    r3 = false_alarms(out)
    from jaxtvfc import io

    io.atomic_write_bytes(out / "roc.json.gz", gzip.compress(json.dumps(r1).encode(), mtime=0))
    io.atomic_write_bytes(out / "restoration.json.gz", gzip.compress(json.dumps(r2).encode(), mtime=0))
    io.atomic_write_bytes(out / "false_alarms.json.gz", gzip.compress(json.dumps(r3).encode(), mtime=0))
    elapsed = time.time() - t0
    io.write_manifest(out / io.MANIFEST, io.finish_manifest(io.new_manifest(
        "detectors_study", wall_s=round(elapsed, 1), devices=jax.device_count())))
    print(f"done in {elapsed:.0f} s ({jax.device_count()} device(s), x64; {out / io.MANIFEST})")
    from jaxtvfc.analysis import detectors_report

    detectors_report.write(out)


if __name__ == "__main__":
    main()
