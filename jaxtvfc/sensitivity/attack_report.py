"""The attack search as a report (what ``jaxtvfc attack-search`` computes and writes).

* :func:`profile_search`: the worst piecewise-linear GPS bias profile on one agent within a
  budget that keeps the detector below ``stealth x threshold`` (:func:`jaxtvfc.sensitivity.attack_search.search`),
  beside the additive and ramp attacks of the same peak, optionally repeated per threshold
  (``chi_table``); writes ``attack_search.json``, ``attack_search.md`` and
  ``attack_search.run_info.json`` (the wall time, gitignored: a rerun that finds the same profile
  writes the same bytes in the other two).
* :func:`number_search`: the scenario's own attack numbers (built-in or a plug-in's) searched in
  a box (:func:`jaxtvfc.sensitivity.attack_search.search_numbers`); writes ``attack_numbers.*``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, NamedTuple, Optional

import numpy as np

from jaxtvfc.errors import ScenarioError

__all__ = ["NumberSearchOptions", "ProfileReport", "ProfileSearchOptions", "number_search", "profile_search"]


def _positive(flag: str, value, integer: bool = False, upper=None) -> None:
    """A finite number > 0 (an integer >= 1 with ``integer``; at most ``upper``), else a ScenarioError on ``flag``."""
    ok = (isinstance(value, int) and value >= 1) if integer else (math.isfinite(value) and value > 0)
    if not ok or (upper is not None and value > upper):
        what = "an integer >= 1" if integer else "a finite number > 0"
        raise ScenarioError(flag, f"must be {what}{f' and at most {upper:g}' if upper is not None else ''}, "
                            f"got {value!r}")


def _seed(seed) -> None:
    if seed < 0:
        raise ScenarioError("--seed", f"must be an integer >= 0, got {seed}")


@dataclasses.dataclass(frozen=True)
class ProfileSearchOptions:
    """Options of :func:`profile_search` (the flags of ``jaxtvfc attack-search --agent --budget``).

    Attributes:
        agent: the attacked agent (1-based).
        budget: B, the bound on the bias norm [m].
        stealth: s, keep the statistic below s x threshold at every step (0 < s <= 1).
        knots, steps, lr: the profile's knots, the optax steps and Adam's step.
        start: the start profile, a ramp to ``start x B``.
        t_start: the onset (``None``: the metrics window's start).
        seed: the noise seed.
        chi_table: thresholds to repeat the search at (``()``: none).

    Raises:
        ScenarioError: on the flag of a value outside its range.
    """

    agent: int
    budget: float
    stealth: float = 0.9
    knots: int = 8
    steps: int = 40
    lr: float = 0.005
    start: float = 0.02
    t_start: Optional[float] = None
    seed: int = 0
    chi_table: tuple[float, ...] = ()

    def __post_init__(self):
        _positive("--stealth", self.stealth, upper=1.0)
        _positive("--budget", self.budget)
        _positive("--knots", self.knots, integer=True)
        _positive("--steps", self.steps, integer=True)
        _positive("--lr", self.lr)
        _positive("--start", self.start, upper=1.0)
        _seed(self.seed)
        for c in self.chi_table:
            _positive("--chi-table", c)


@dataclasses.dataclass(frozen=True)
class NumberSearchOptions:
    """Options of :func:`number_search` (``jaxtvfc attack-search --numbers KEY=LO:HI``).

    Raises:
        ScenarioError: on the flag of a value outside its range.
    """

    stealth: float = 0.9
    steps: int = 40
    lr: float = 0.005
    seed: int = 0

    def __post_init__(self):
        _positive("--stealth", self.stealth, upper=1.0)
        _positive("--steps", self.steps, integer=True)
        _positive("--lr", self.lr)
        _seed(self.seed)


class ProfileReport(NamedTuple):
    """What :func:`profile_search` found: the report dict (``attack_search.json``), its Markdown,
    the search's :class:`~jaxtvfc.sensitivity.attack_search.SearchResult` and the reference attacks."""

    report: dict
    text: str
    result: Any
    reference: dict


def _write_timings(path: Path, command: str, wall_s: float) -> None:
    from jaxtvfc import io

    io.write_manifest(path, io.finish_manifest(io.new_manifest(command, wall_s=round(wall_s, 3))))


def _search_one(cfg, params, key, agent: int, t_start: float, opts: ProfileSearchOptions):
    import jaxtvfc.sensitivity.attack_search as A

    r = A.search(cfg, params, key, agent, opts.budget, opts.stealth, n_knots=opts.knots, steps=opts.steps,
                 lr=opts.lr, start_fraction=opts.start, t_start=t_start)
    peak = r.knots[int(np.argmax(np.linalg.norm(r.knots, axis=1)))]
    ref = A.reference_attacks(cfg, params, key, agent, peak, t_start)
    return r, ref, peak


def _profile_lines(name: str, mode: str, r, ref, peak, opts: ProfileSearchOptions) -> list[str]:
    lines = [f"{name} ({mode}), agent {opts.agent}, B = {opts.budget} m, stealth {opts.stealth}",
             "", "| attack | peak [m] | damage int_W (1-I) dt | max D / chi | detected |", "|---|---|---|---|---|",
             f"| found profile (K={opts.knots}) | {np.linalg.norm(peak):.3g} | {r.damage:.4g} | "
             f"{r.kl_max / r.chi:.3f} | {r.detected} |",
             f"| start (ramp to {opts.start:g} B) | {opts.start * opts.budget:.3g} | {r.damage_start:.4g} | | |"]
    for k, v in ref.items():
        lines.append(f"| {k} (same peak) | {np.linalg.norm(peak):.3g} | {v[0]:.4g} | {v[1] / r.chi:.3g} | {v[2]} |")
    return lines


def profile_search(sc, opts: ProfileSearchOptions, out) -> ProfileReport:
    """The worst bias profile on ``opts.agent`` (module docstring), written to ``out``.

    Raises:
        ScenarioError: on ``--agent`` (not an agent of the scenario) or ``--t-start`` (outside the run).
    """
    import jax.numpy as jnp
    import jax.random as jr

    from jaxtvfc import io

    cfg, p = sc.config, sc.params
    if not 1 <= opts.agent <= cfg.n_agents:
        raise ScenarioError("--agent", f"must be an agent of the scenario, 1..{cfg.n_agents}, got {opts.agent}")
    t_end = cfg.n_steps * cfg.dt
    if opts.t_start is not None and not 0 <= opts.t_start < t_end:
        raise ScenarioError("--t-start", f"must lie in the run [0, {t_end:g}) s, got {opts.t_start:g}")
    agent, key = opts.agent - 1, jr.key(opts.seed)
    t_start = float(p.window[0]) if opts.t_start is None else opts.t_start
    t0 = time.perf_counter()
    r, ref, peak = _search_one(cfg, p, key, agent, t_start, opts)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rep: dict[str, Any] = dict(
        scenario=sc.name, mode=cfg.mode.value, agent=opts.agent, budget=opts.budget, stealth=opts.stealth,
        knots=opts.knots, steps=opts.steps, chi=r.chi,
        constraint="projection (budget) + exterior quadratic penalty (stealth) + exact certification",
        times=r.times.tolist(), profile=r.knots.tolist(), damage=r.damage, damage_start=r.damage_start,
        kl_max_over_chi=r.kl_max / r.chi, detected=r.detected, certify_scale=r.scale, peak=float(np.linalg.norm(peak)),
        reference={k: dict(damage=v[0], kl_max_over_chi=v[1] / r.chi, detected=v[2]) for k, v in ref.items()})
    lines = _profile_lines(sc.name, cfg.mode.value, r, ref, peak, opts)
    if opts.chi_table:
        lines += ["", "| chi | damage (undetected) | max D / chi | peak [m] | detected |", "|---|---|---|---|---|"]
        rep["chi_table"] = []
        for c in opts.chi_table:
            rc, _, pk = _search_one(cfg, p._replace(chi=jnp.asarray(c, p.chi.dtype)), key, agent, t_start, opts)
            rep["chi_table"].append(dict(chi=c, damage=rc.damage, kl_max_over_chi=rc.kl_max / c,
                                         peak=float(np.linalg.norm(pk)), detected=rc.detected))
            lines.append(f"| {c:g} | {rc.damage:.4g} | {rc.kl_max / c:.3f} | {np.linalg.norm(pk):.3g} | "
                         f"{rc.detected} |")
    text = "\n".join(lines)
    io.atomic_write_text(out / "attack_search.json", json.dumps(rep, indent=2) + "\n")
    io.atomic_write_text(out / "attack_search.md", text + "\n")
    _write_timings(out / "attack_search.run_info.json", "attack-search", time.perf_counter() - t0)
    return ProfileReport(rep, text, r, ref)


def number_search(doc: dict, sc, ranges, opts: NumberSearchOptions, out) -> str:
    """The most damaging attack numbers in the box ``ranges`` (``(key, lo, hi, ...)`` of ``attack[q].NAME``
    keys) that stay below ``stealth x threshold``, written to ``out``; returns the Markdown report.

    Raises:
        ScenarioError: on ``--numbers``, a key that is not one attack table's number.
    """
    import jax.random as jr

    from jaxtvfc import io
    import jaxtvfc.sensitivity.attack_search as A
    import jaxtvfc.sensitivity.derivatives as S

    keys, bounds = [r[0] for r in ranges], [(r[1], r[2]) for r in ranges]
    for k in keys:
        if not k.startswith("attack["):
            raise ScenarioError("--numbers", f"{k!r}: only attack numbers (attack[q].NAME) are searched; the "
                                "detector, gains and filter are the defence under test")
    cfg, p = sc.config, sc.params
    inputs = S.resolve_keys(doc, p, keys, cfg)
    lo, hi = [], []
    for k, (a, b) in zip(inputs, bounds):
        if k.how != "row":
            raise ScenarioError("--numbers", f"{k.key!r} is not one attack table's number")
        lo += [a] * k.value.size
        hi += [b] * k.value.size
    t0 = time.perf_counter()
    r = A.search_numbers(cfg, p, jr.key(opts.seed), inputs, np.array(lo), np.array(hi), opts.stealth,
                         steps=opts.steps, lr=opts.lr)
    rep = dict(scenario=sc.name, mode=cfg.mode.value, stealth=opts.stealth, steps=opts.steps, threshold=r.chi,
               constraint="box (projection) + exterior quadratic penalty (stealth) + exact certification",
               numbers={lab: dict(lo=float(a), hi=float(b), start=float(s0), found=float(f))
                        for lab, a, b, s0, f in zip(r.labels, r.lo, r.hi, r.start, r.found)},
               damage=r.damage, damage_start=r.damage_start, max_statistic_over_threshold=r.kl_max / r.chi,
               detected=r.detected, certify_scale=r.scale)
    lines = [f"{sc.name} ({cfg.mode.value}): the scenario's attack numbers, stealth {opts.stealth} "
             f"(threshold {r.chi:.4g})", "", "| number | box | start | found |", "|---|---|---|---|"]
    lines += [f"| {lab} | [{a:.4g}, {b:.4g}] | {s0:.4g} | {f:.4g} |"
              for lab, a, b, s0, f in zip(r.labels, r.lo, r.hi, r.start, r.found)]
    lines += ["", f"damage int_W (1-I) dt: {r.damage_start:.4g} at the start -> {r.damage:.4g} found; "
              f"max D / threshold {r.kl_max / r.chi:.3f}; detected {r.detected}"]
    text = "\n".join(lines)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    io.atomic_write_text(out / "attack_numbers.json", json.dumps(rep, indent=2) + "\n")
    io.atomic_write_text(out / "attack_numbers.md", text + "\n")
    _write_timings(out / "attack_numbers.run_info.json", "attack-search --numbers", time.perf_counter() - t0)
    return text
