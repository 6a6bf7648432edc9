r"""Global sensitivity of one scenario: Morris screening or Sobol indices over a box of scalar keys.

:func:`global_sensitivity` is what ``jaxtvfc gsa SCENARIO --vary KEY=LO:HI ... --method
morris|sobol`` computes and writes (``jaxtvfc sobol`` is its alias for ``--method sobol`` with the
local elasticities at the box centre, in the ``sobol.*`` layout). SALib does the design and the
statistics (:mod:`jaxtvfc.sensitivity.sobol`: SALib's key names ``S1``, ``ST``, ``S2``, ``mu``,
``mu_star``, ``sigma`` and their ``_conf``); the runs are one compiled ``vmap`` of the objective
(:func:`~jaxtvfc.sensitivity.sobol.scenario_model`), the noise averaged over ``seeds`` draws
common to every sample (one draw: the indices of that draw).

With ``elasticity`` the local elasticity :math:`(\partial J/\partial p)\,p/J` at the centre of the
box sits beside each index (:func:`jaxtvfc.sensitivity.local.local_sensitivity` of the scenario
with every varied key set to its centre, seed ``seed``, one draw).

Layouts (``GsaOptions.layout``):

* ``"gsa"``: ``gsa.json`` (the options, the runs, the noise, the rows, ``S2`` pairs),
  ``gsa.md``, ``samples.npz`` (``X``, ``Y``, names, bounds: re-analyse with SALib directly),
  ``run_info.json`` (the command, wall time);
* ``"sobol"``: ``sobol.json`` (objective, n, runs, rows, mean of Y), ``sobol.md`` and
  ``sobol.run_info.json`` (wall time, gitignored: a rerun writes the same bytes in ``sobol.*``).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple, Optional

import numpy as np

from jaxtvfc.errors import ScenarioError
import jaxtvfc.sensitivity.derivatives as S

__all__ = ["GsaOptions", "GsaResult", "global_sensitivity"]

METHODS = ("morris", "sobol")
LAYOUTS = ("gsa", "sobol")


@dataclasses.dataclass(frozen=True)
class GsaOptions:
    """Options of :func:`global_sensitivity` (the flags of ``jaxtvfc gsa``).

    Attributes:
        method: ``"morris"`` (elementary effects: ``r (D + 1)`` runs) or ``"sobol"`` (Saltelli:
            ``n (D + 2)`` runs, ``n (2D + 2)`` with ``second_order``).
        objective: one of :data:`~jaxtvfc.sensitivity.derivatives.OBJECTIVES`.
        n: sobol: SALib's base sample size (a power of 2).
        r, levels: morris: trajectories and grid levels.
        seeds: noise draws averaged per sample (common to every sample).
        seed: SALib's seed and the noise seed (``jax.random.key(seed)``).
        second_order: sobol: also ``S2``.
        elasticity: the local elasticity at the box centre beside each index.
        layout: ``"gsa"`` or ``"sobol"`` (module docstring).

    Raises:
        ScenarioError: on the flag of a value outside its range.
    """

    method: str = "morris"
    objective: str = "restoration_window"
    n: int = 64
    r: int = 10
    levels: int = 4
    seeds: int = 1
    seed: int = 0
    second_order: bool = False
    elasticity: bool = False
    layout: str = "gsa"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ScenarioError("--method", f"must be one of {', '.join(METHODS)}, got {self.method!r}")
        S.check_objective(self.objective)
        for name in ("n", "r", "levels", "seeds"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ScenarioError(f"--{name}", f"must be an integer >= 1, got {v}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {self.seed}")
        if self.layout not in LAYOUTS:
            raise ScenarioError("layout", f"must be one of {', '.join(LAYOUTS)}, got {self.layout!r}")
        if self.layout == "sobol" and (self.method != "sobol" or self.second_order):
            raise ScenarioError("layout", "the sobol layout holds first and total Sobol indices only")


class GsaResult(NamedTuple):
    """What :func:`global_sensitivity` computed and wrote.

    Attributes:
        rows: one dict per key (``key``, ``bounds``, the method's indices, ``elasticity``).
        pairs: sobol with ``second_order``: one dict per pair (``keys``, ``S2``, ``S2_conf``).
        X, Y: the samples and the objective at each.
        wall_s: seconds of the runs and the analysis.
        text: the Markdown report.
        written: the files written, relative to ``out``.
    """

    rows: list
    pairs: list
    X: np.ndarray
    Y: np.ndarray
    wall_s: float
    text: str
    written: tuple[str, ...]


def _f(x) -> float:
    return float(x) if x is not None else float("nan")


def _centre_elasticities(doc: dict, keys, bounds, opts: GsaOptions) -> list[float]:
    """d log J / d log p at the box centre: the scenario rebuilt with every varied key at its centre."""
    from jaxtvfc.scenario import build_scenario
    from jaxtvfc.sensitivity.local import LocalOptions, local_sensitivity
    from jaxtvfc.sweep.spec import set_key

    doc_c = copy.deepcopy(doc)
    for k, (lo, hi) in zip(keys, bounds):
        set_key(doc_c, k, 0.5 * (lo + hi), k)
    sc_c = build_scenario(doc_c)
    loc = local_sensitivity(doc_c, sc_c, keys, LocalOptions(objective=opts.objective, seed=opts.seed))
    return [r.elasticity for r in loc.rows]


def _morris(problem, f, opts: GsaOptions):
    from jaxtvfc.sensitivity.sobol import morris_indices

    Si, X, Y = morris_indices(problem, f, opts.r, levels=opts.levels, seed=opts.seed)
    rows = [dict(key=k, bounds=problem["bounds"][j], mu=_f(Si["mu"][j]), mu_star=_f(Si["mu_star"][j]),
                 sigma=_f(Si["sigma"][j]), mu_star_conf=_f(Si["mu_star_conf"][j]))
            for j, k in enumerate(problem["names"])]
    return rows, [], X, Y


def _sobol(problem, f, opts: GsaOptions):
    from jaxtvfc.sensitivity.sobol import sobol_indices

    Si, X, Y = sobol_indices(problem, f, opts.n, seed=opts.seed, second_order=opts.second_order)
    num = float if opts.layout == "sobol" else _f
    rows = [dict(key=k, bounds=problem["bounds"][j], S1=num(Si["S1"][j]), S1_conf=num(Si["S1_conf"][j]),
                 ST=num(Si["ST"][j]), ST_conf=num(Si["ST_conf"][j])) for j, k in enumerate(problem["names"])]
    pairs: list[dict[str, Any]] = []
    if opts.second_order:
        keys = problem["names"]
        S2, S2c = np.asarray(Si["S2"], float), np.asarray(Si["S2_conf"], float)
        pairs = [dict(keys=[keys[i], keys[j]], S2=float(S2[i, j]), S2_conf=float(S2c[i, j]))
                 for i in range(len(keys)) for j in range(i + 1, len(keys))]
    return rows, pairs, X, Y


def _noise(opts: GsaOptions) -> str:
    return (f"averaged over {opts.seeds} noise draws" if opts.seeds > 1 else "one fixed noise draw") + \
        " (common to every sample)"


def _gsa_text(rows, pairs, Y, opts: GsaOptions) -> str:
    """``gsa.md``."""
    el = opts.elasticity
    tail = " d log J / d log p (centre) |" if el else ""
    if opts.method == "morris":
        lines = ["| key | range | mu* [95 % conf] | mu | sigma |" + tail, "|---|---|---|---|---|" + "---|" * el]
        lines += [f"| `{r['key']}` | [{r['bounds'][0]:g}, {r['bounds'][1]:g}] | {r['mu_star']:.4g} ± "
                  f"{r['mu_star_conf']:.2g} | {r['mu']:.4g} | {r['sigma']:.4g} |"
                  + (f" {r['elasticity']:.3g} |" if el else "") for r in rows]
    else:
        lines = ["| key | range | S1 [95 % conf] | ST [95 % conf] |" + tail, "|---|---|---|---|" + "---|" * el]
        lines += [f"| `{r['key']}` | [{r['bounds'][0]:g}, {r['bounds'][1]:g}] | {r['S1']:.3f} ± {r['S1_conf']:.3f} | "
                  f"{r['ST']:.3f} ± {r['ST_conf']:.3f} |" + (f" {r['elasticity']:.3g} |" if el else "") for r in rows]
        if pairs:
            lines += ["", "| pair | S2 [95 % conf] |", "|---|---|"]
            lines += [f"| `{p['keys'][0]}` x `{p['keys'][1]}` | {p['S2']:.3f} ± {p['S2_conf']:.3f} |" for p in pairs]
    head = [f"# {opts.method} indices of `{opts.objective}` ({len(Y)} runs, {_noise(opts)})", ""]
    return "\n".join(head + lines) + "\n"


def _sobol_text(rows, Y, opts: GsaOptions) -> str:
    """``sobol.md`` (without its final newline)."""
    lines = [f"Sobol indices of {opts.objective} ({len(Y)} runs), local elasticity at the centre",
             "", "| key | range | S1 [95 % conf] | ST [95 % conf] | d log J / d log p (centre) |",
             "|---|---|---|---|---|"]
    lines += [f"| `{r['key']}` | [{r['bounds'][0]:g}, {r['bounds'][1]:g}] | {r['S1']:.3f} ± {r['S1_conf']:.3f} | "
              f"{r['ST']:.3f} ± {r['ST_conf']:.3f} | {r['elasticity']:.3g} |" for r in rows]
    return "\n".join(lines)


def _write(out: Path, rows, pairs, X, Y, problem, wall: float, opts: GsaOptions, provenance: dict) -> tuple:
    from jaxtvfc import io
    from jaxtvfc.sensitivity.sobol import save_samples

    out.mkdir(parents=True, exist_ok=True)
    if opts.layout == "sobol":
        text = _sobol_text(rows, Y, opts)
        body = dict(objective=opts.objective, n=opts.n, runs=int(len(Y)), rows=rows, y_mean=float(np.mean(Y)))
        io.atomic_write_text(out / "sobol.json", json.dumps(body, indent=2) + "\n")
        io.atomic_write_text(out / "sobol.md", text + "\n")
        io.write_manifest(out / "sobol.run_info.json",
                          io.finish_manifest(io.new_manifest("sobol", wall_s=round(wall, 3))))
        return text, ("sobol.json", "sobol.md", "sobol.run_info.json")
    text = _gsa_text(rows, pairs, Y, opts)
    meta = dict(objective=opts.objective, method=opts.method, seeds=opts.seeds, seed=opts.seed,
                second_order=bool(opts.second_order), scenario=str(provenance.get("scenario", "")),
                overrides=list(provenance.get("overrides", ())))
    save_samples(out / "samples.npz", problem, X, Y, opts.method, meta)
    extra = dict(S2=pairs) if opts.second_order else {}
    io.atomic_write_text(out / "gsa.json", json.dumps(dict(**meta, runs=int(len(Y)), noise=_noise(opts), rows=rows,
                                                           **extra), indent=2) + "\n")
    io.atomic_write_text(out / "gsa.md", text)
    io.atomic_write_text(out / "run_info.json", json.dumps(dict(argv=list(provenance.get("argv", ())), wall_s=wall),
                                                           indent=2) + "\n")
    return text, ("samples.npz", "gsa.json", "gsa.md", "run_info.json")


def global_sensitivity(doc: dict, sc, ranges: Sequence[tuple], opts: GsaOptions, out,
                       provenance: Optional[dict] = None) -> GsaResult:
    """Morris or Sobol indices of one objective over the box ``ranges`` of scalar keys, written to ``out``.

    Args:
        doc, sc: the scenario document and the scenario built from it.
        ranges: ``(key, lo, hi, ...)`` per varied key (``jaxtvfc.cli._common.Range``).
        opts: the method and its sizes.
        out: the output folder (created).
        provenance: ``scenario`` (its path), ``overrides`` and ``argv``, recorded in the ``gsa`` layout.

    Raises:
        ScenarioError: on ``--vary``, a key holding more than one number.
    """
    import jax.random as jr

    from jaxtvfc.sensitivity.sobol import scenario_model

    keys = [r[0] for r in ranges]
    bounds = [[float(r[1]), float(r[2])] for r in ranges]
    f, _ = scenario_model(doc, sc, keys, opts.objective, jr.key(opts.seed), seeds=opts.seeds)
    problem = dict(num_vars=len(keys), names=keys, bounds=bounds)
    t0 = time.perf_counter()
    rows, pairs, X, Y = (_morris if opts.method == "morris" else _sobol)(problem, f, opts)
    wall = time.perf_counter() - t0
    if opts.elasticity:
        for row, e in zip(rows, _centre_elasticities(doc, keys, bounds, opts)):
            row["elasticity"] = e
    text, written = _write(Path(out), rows, pairs, X, Y, problem, wall, opts, provenance or {})
    return GsaResult(rows, pairs, np.asarray(X), np.asarray(Y), wall, text, written)
