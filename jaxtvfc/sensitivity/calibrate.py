r"""Calibration: fit free scenario numbers to target metric values through the closed loop.

A *row* is one scenario (its Config and Params) with targets :math:`y_{r,m}` for some of the
differentiable objectives :data:`jaxtvfc.sensitivity.derivatives.OBJECTIVES` (``rbar_exp`` is
Table I's :math:`\bar R_s^{exp}`, ``eq:def:RS:exp``). The free numbers :math:`\theta \in [lo, hi]`
(scenario keys, one scalar each, :func:`make_free`) are shared by every row (one hardware). With
:math:`J_{r,m}(\theta)` the objective averaged over S common noise seeds and the scale
:math:`s_{r,m} =` ``rel_tol`` :math:`\max(|y_{r,m}|,` ``abs_floor``:math:`)`,

.. math:: r_{r,m}(\theta) = (J_{r,m}(\theta) - y_{r,m}) / s_{r,m}, \qquad L(\theta) = \sum r^2 .

:math:`|r| \le 1` means "within ``rel_tol`` of the target": a *tolerance*, not a noise model (the
paper gives one flight per row and no error bar), so :math:`L` is a distance, not a likelihood.

**The fit** (:func:`calibrate`), in three stages, each a measurement:

1. *Global design.* A scrambled Sobol design (``scipy.stats.qmc``) of ``design`` points over the
   box (a free number with ``log`` is uniform in its logarithm), every point averaged over the
   same S fit seeds, all points x seeds of one Config in ONE batched call of the engine
   (:func:`jaxtvfc.engine.run_batch`: ``rbar_exp`` and ``restoration_window`` are its summaries;
   other objectives run :func:`~jaxtvfc.sensitivity.derivatives.run_objectives` under one ``vmap``).
2. *Bounded least squares* from the ``starts`` best design points:
   ``scipy.optimize.least_squares(method="trf")`` on the unit box of the free numbers marked
   ``fit`` (the others are held at the start's design values: step-grid numbers such as
   ``tuning.t_tune`` have derivative 0 almost everywhere), with the forward-mode Jacobian
   (``jax.jacfwd`` through the closed loop, one pass carrying every tangent, the residuals and
   Jacobian computed together). Per start: scipy's ``status`` and message, ``nfev``, ``njev``,
   the cost :math:`\tfrac12 L`, the first-order optimality (the infinity norm of the projected
   gradient) and which bounds are active.
3. *Held-out check.* The default numbers (the scenario's own) and the calibrated ones are
   evaluated on the fit seeds and on S held-out seeds (another master key: the key sets are
   disjoint, checked), giving four losses.

**Uncertainty** is a labelled *tolerance set*, never a confidence interval: the design points
(fit seeds) whose every target is within tolerance, with each free number's range over them; and
for the free number named ``slice_key`` (the tuning rate gamma in the Table I study) the interval
of values whose targets are all within tolerance along a slice through the calibrated point (the
other numbers held there; a slice, not a re-optimised profile).

**Reach per mechanism.** A *mechanism* is a named group of free numbers (tuning, lag, sensor
noise, filter): a Sobol sub-design of ``mechanism_points`` over its numbers with every other number
at its default, evaluated in the same batched call, says which rows that mechanism alone can bring
within tolerance and at what values (the point closest to each row's target).

**A derivative that is structurally 0 at a bound is not evidence of non-identifiability.** The
first-order lag ``realism.actuator_tau`` enters as :math:`e^{-\Delta t/\tau}` (``dynamics.actuator_step``):
at :math:`\tau = 0` the code takes a branch (derivative exactly 0) and :math:`e^{-\Delta t/\tau}`
is flat to all orders as :math:`\tau \to 0^+`, so a gradient method started there cannot leave it.
The study therefore bounds the lag below by 2 ms (decay :math:`e^{-5}`, derivative non-zero) and
relies on the global design, not on the gradient, for the region near 0.

**Paired and unpaired reference.** ``rbar_exp`` is measured against the attack-free twin on the same
noise (paired). The unpaired reading (the paper's: two separate flights) is reported beside it:
:func:`jaxtvfc.engine.unpaired_rbar` pairs seed s with the attack-free run of seed s + 1 (mod S).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxtvfc.config import Config, Params
from jaxtvfc.engine import seed_keys
from jaxtvfc.errors import ScenarioError
import jaxtvfc.sensitivity.derivatives as S

__all__ = ["CalibrateOptions", "Free", "Mechanism", "Row", "apply_free", "calibrate", "evaluate", "make_free",
           "residuals_and_jacobian", "tolerance_slice"]

#: Objectives the engine's summary holds (the design's fast path): objective -> Summary field.
_ENGINE_FIELDS = {"rbar_exp": "modified_restoration", "restoration_window": "restoration_window"}


class Free(NamedTuple):
    """One free number: a scenario key (one scalar), its Params leaf, its bounds and its default.

    ``log``: the design is uniform in :math:`\\log_{10}` of the number (a scale parameter);
    ``fit``: least squares moves it (else it is held at the start's design value).
    """

    key: str
    leaf: str
    row: int | None
    lo: float
    hi: float
    base: float
    log: bool = False
    fit: bool = True


class Mechanism(NamedTuple):
    """A named group of free numbers whose reach is measured alone (the others at their defaults)."""

    name: str
    keys: tuple[str, ...]


class Row(NamedTuple):
    """One scenario with targets: ``targets`` maps objective names to values."""

    name: str
    cfg: Config
    params: Params
    doc: dict
    targets: dict


@dataclasses.dataclass(frozen=True)
class CalibrateOptions:
    """Options of :func:`calibrate` (the CLI and the study files build them).

    Attributes:
        design: Sobol points of the global design (a power of 2).
        seeds: common noise seeds per evaluation (the fit seeds: ``seed_keys(seed, seeds)``).
        seed: master seed of the fit seeds.
        holdout_seed: master seed of the held-out seeds (must differ from ``seed``).
        starts: least-squares starts (the best design points).
        max_nfev: residual evaluations per start (each also computes the Jacobian).
        rel_tol, abs_floor: the residual scale ``rel_tol * max(|y|, abs_floor)``.
        temperature: T of ``soft_min_index``.
        relax: ``Config.relax`` (smooth estimator switches) for every evaluation.
        mechanism_points: Sobol points of each mechanism's sub-design.
        slice_key: the free number of the tolerance slice through the calibrated point ("" = none).
        slice_points: values on that slice (uniform in the number's scale).
        slice_lo, slice_hi: the slice's range (0, 0: the number's bounds).
    """

    design: int = 64
    seeds: int = 16
    seed: int = 0
    holdout_seed: int = 1
    starts: int = 2
    max_nfev: int = 8
    rel_tol: float = 0.1
    abs_floor: float = 1e-3
    temperature: float = 0.01
    relax: bool = False
    mechanism_points: int = 8
    slice_key: str = ""
    slice_points: int = 16
    slice_lo: float = 0.0
    slice_hi: float = 0.0

    def __post_init__(self):
        for name in ("design", "seeds", "starts", "max_nfev", "mechanism_points", "slice_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ScenarioError(f"calibrate.{name}", f"must be an integer >= 1, got {v!r}")
        if self.design & (self.design - 1):
            raise ScenarioError("calibrate.design", f"must be a power of 2 (Sobol balance), got {self.design}")
        if self.mechanism_points & (self.mechanism_points - 1):
            raise ScenarioError("calibrate.mechanism_points", f"must be a power of 2, got {self.mechanism_points}")
        if self.starts > self.design:
            raise ScenarioError("calibrate.starts", f"must be <= design ({self.design}), got {self.starts}")
        if self.holdout_seed == self.seed:
            raise ScenarioError("calibrate.holdout_seed", f"must differ from seed ({self.seed}): held-out seeds are disjoint")
        if (self.slice_lo, self.slice_hi) != (0.0, 0.0) and not 0 < self.slice_lo < self.slice_hi:
            raise ScenarioError("calibrate.slice_lo", f"need 0 < slice_lo < slice_hi, got {self.slice_lo}, {self.slice_hi}")
        if not (self.rel_tol > 0 and self.abs_floor > 0 and self.temperature > 0):
            raise ScenarioError("calibrate.rel_tol", "rel_tol, abs_floor and temperature must be > 0")


def make_free(doc: dict, params: Params, key: str, lo: float, hi: float, *, log: bool = False,
              fit: bool = True) -> Free:
    """The :class:`Free` of a scenario key (``gains.kappa_g``, ``attack[0].delta``).

    Raises:
        ScenarioError: on ``--free``: bounds not ordered (or not positive with ``log``), an unknown
            key, or a key holding several numbers.
    """
    if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
        raise ScenarioError("--free", f"{key}: bounds must be finite with LO < HI, got {lo}:{hi}")
    if log and lo <= 0:
        raise ScenarioError("--free", f"{key}: a log-scaled number needs LO > 0, got {lo}")
    leaf, q = S.check_wrt_key(key)
    arr = np.asarray(getattr(params, leaf), dtype=float)
    if q is not None:
        rows = S.attack_rows(doc, arr.shape[0])
        if q >= len(rows):
            raise ScenarioError("--free", f"{key}: the scenario has {len(rows)} [[attack]] table(s)")
        if arr.ndim != 1:
            raise ScenarioError("--free", f"{key} holds {arr.shape[1]} numbers: free numbers must be scalar keys")
        return Free(key, leaf, rows[q], float(lo), float(hi), float(arr[rows[q]]), bool(log), bool(fit))
    p0 = float(np.max(np.abs(arr))) if arr.size else 0.0
    return Free(key, leaf, None, float(lo), float(hi), p0, bool(log), bool(fit))


def apply_free(params: Params, free: Sequence[Free], theta) -> Params:
    """Params with each free number set to ``theta[i]``: an attack key sets its agent's row; any
    other key scales its leaf so that its largest magnitude becomes ``theta[i]`` (a leaf set with one
    number is set to exactly that number), or fills a leaf that is zero everywhere."""
    changes = {}
    for i, f in enumerate(free):
        leaf = changes.get(f.leaf, getattr(params, f.leaf))
        th = jnp.asarray(theta[i]).astype(leaf.dtype)
        if f.row is not None:
            leaf = leaf.at[f.row].set(th)
        elif f.base == 0.0:
            leaf = jnp.full(leaf.shape, th, leaf.dtype)
        else:
            leaf = leaf * (th / f.base)
        changes[f.leaf] = leaf
    return params._replace(**changes)


def _to_value(free: Sequence[Free], u, xp=np):
    """Unit-box coordinates ``u (..., D)`` -> values (linear, or uniform in log10 for ``log``)."""
    lo = np.asarray([np.log10(f.lo) if f.log else f.lo for f in free])
    hi = np.asarray([np.log10(f.hi) if f.log else f.hi for f in free])
    z = lo + u * (hi - lo)
    is_log = np.asarray([f.log for f in free])
    return xp.where(is_log, 10.0 ** z, z)


def _to_unit(free: Sequence[Free], theta) -> np.ndarray:
    theta = np.asarray(theta, float)
    lo = np.asarray([np.log10(f.lo) if f.log else f.lo for f in free])
    hi = np.asarray([np.log10(f.hi) if f.log else f.hi for f in free])
    z = np.where([f.log for f in free], np.log10(np.maximum(theta, 1e-300)), theta)
    return (z - lo) / (hi - lo)


def _pieces(rows: Sequence[Row], rel_tol: float, abs_floor: float):
    labels, pieces = [], []
    for i, r in enumerate(rows):
        for m, y in r.targets.items():
            if m not in S.OBJECTIVES:
                raise ScenarioError("--target", f"unknown metric {m!r}; allowed: {', '.join(S.OBJECTIVES)}")
            labels.append(f"{r.name}:{m}")
            pieces.append((i, m, float(y), rel_tol * max(abs(float(y)), abs_floor)))
    return labels, pieces


# --- evaluation: many points x common seeds in one batched call per Config --------------------------


def _unpaired(index_mean: np.ndarray, rbar: np.ndarray) -> np.ndarray:
    from jaxtvfc.engine import unpaired_rbar

    ref = index_mean / np.where(rbar < 1, 1 - rbar, 1.0)  # the twin's mean index on the window
    return unpaired_rbar(index_mean, ref, axis=-1)


def evaluate(rows: Sequence[Row], free: Sequence[Free], thetas, keys, *, temperature: float = 0.01,
             unpaired: bool = False) -> dict:
    """Every row's target objectives at ``P`` points ``thetas (P, D)``, each averaged over ``keys``.

    Rows sharing a Config run together: all their points x seeds in ONE batched call of the engine
    (``rbar_exp``, ``restoration_window``), else of ``vmap(run_objectives)``.

    Returns:
        ``{(row index, metric): (mean (P,), standard error of the mean over seeds (P,))}`` and,
        with ``unpaired``, ``(row index, "rbar_exp_unpaired")`` for rows targeting ``rbar_exp``.
    """
    from jaxtvfc.engine import run_batch, stack_params

    thetas = np.atleast_2d(np.asarray(thetas, float))
    P, K = thetas.shape[0], int(keys.shape[0])
    out = {}
    by_cfg: dict = {}
    for i, r in enumerate(rows):
        by_cfg.setdefault(r.cfg, []).append(i)
    for cfg, idx in by_cfg.items():
        metrics_needed = sorted({m for i in idx for m in rows[i].targets})
        if all(m in _ENGINE_FIELDS for m in metrics_needed):
            ps = [apply_free(rows[i].params, free, jnp.asarray(th)) for i in idx for th in thetas]
            ps = jax.tree_util.tree_map(np.asarray, ps)
            big = stack_params([p for p in ps for _ in range(K)])
            kk = jnp.tile(keys, (len(ps),)) if keys.ndim == 1 else jnp.tile(keys, (len(ps), 1))
            res = run_batch(cfg, big, kk).summary
            for j, i in enumerate(idx):
                sl = slice(j * P * K, (j + 1) * P * K)
                for m in rows[i].targets:
                    v = np.asarray(getattr(res, _ENGINE_FIELDS[m]), float)[sl].reshape(P, K)
                    out[(i, m)] = (v.mean(1), v.std(1, ddof=1) / np.sqrt(K) if K > 1 else np.zeros(P))
                if unpaired and "rbar_exp" in rows[i].targets:
                    a = np.asarray(res.mean_index_window, float)[sl].reshape(P, K)
                    rb = np.asarray(res.modified_restoration, float)[sl].reshape(P, K)
                    u = _unpaired(a, rb)
                    out[(i, "rbar_exp_unpaired")] = (u.mean(1), u.std(1, ddof=1) / np.sqrt(K) if K > 1 else np.zeros(P))
        else:
            fn = _values_kernel(cfg, float(temperature))
            for i in idx:
                v = np.asarray(fn(rows[i].params, tuple(free), jnp.asarray(thetas), keys))  # (P, K, 6)
                for m in rows[i].targets:
                    x = v[:, :, S.OBJECTIVES.index(m)]
                    out[(i, m)] = (x.mean(1), x.std(1, ddof=1) / np.sqrt(K) if K > 1 else np.zeros(P))
    return out


_VALUE_KERNELS: dict = {}


def _values_kernel(cfg: Config, temperature: float):
    k = (cfg, temperature)
    if k not in _VALUE_KERNELS:
        def fn(params, free, thetas, keys):
            def one(th, kk):
                return jnp.asarray(S.run_objectives(cfg, apply_free(params, free, th), kk, temperature=temperature))
            return jax.vmap(lambda th: jax.vmap(lambda kk: one(th, kk))(keys))(thetas)
        _VALUE_KERNELS[k] = jax.jit(fn, static_argnums=(1,))
    return _VALUE_KERNELS[k]


def _residuals_at(rows, free, thetas, keys, pieces, temperature, unpaired=False):
    ev = evaluate(rows, free, thetas, keys, temperature=temperature, unpaired=unpaired)
    res = np.stack([(ev[(i, m)][0] - y) / s for i, m, y, s in pieces], axis=1)
    vals = np.stack([ev[(i, m)][0] for i, m, _, _ in pieces], axis=1)
    se = np.stack([ev[(i, m)][1] for i, m, _, _ in pieces], axis=1)
    unp = np.stack([ev[(i, "rbar_exp_unpaired")][0] if (i, "rbar_exp_unpaired") in ev else np.full(len(thetas), np.nan)
                    for i, _, _, _ in pieces], axis=1)
    return res, vals, se, unp


# --- least squares: residuals and their forward-mode Jacobian --------------------------------------

_ROW_KERNELS: dict = {}
"""(cfg, temperature, free, fit mask) -> the jitted forward-mode kernel of one row (one compile per
Config, shared by every row, start and call with that Config)."""


def _row_kernel(cfg: Config, temperature: float, free: tuple, fit: tuple):
    """``(params0, theta_all (D,), u_fit (F,), keys) -> (values (6,), jac (6, F))``: the objectives
    (mean over the keys) and their Jacobian w.r.t. the fitted unit-box coordinates, one forward pass.

    The values are traced a second time beside the Jacobian (``has_aux`` of a separate call), not
    taken from the Jacobian's pass: the committed calibration was computed so, and taking them from
    the same pass fuses them differently and moves the last bits of the least-squares cost
    (measured on a 2-mode mini study: cost 44.4701273021503 -> 44.47012730215029).
    """
    k = (cfg, float(temperature), free, fit)
    if k not in _ROW_KERNELS:
        fit_idx = np.flatnonzero(fit)
        sub = [free[j] for j in fit_idx]

        def one(params, theta_all, u, keys):
            def vals(uu):
                th = jnp.asarray(theta_all).at[fit_idx].set(_to_value(sub, uu, jnp))
                p = apply_free(params, free, th)
                v = jax.vmap(lambda kk: jnp.asarray(S.run_objectives(cfg, p, kk, temperature=temperature)))(keys)
                return jnp.mean(v, axis=0)

            jac, v = jax.jacfwd(lambda uu: (vals(uu), vals(uu)), has_aux=True)(u)
            return v, jac

        _ROW_KERNELS[k] = jax.jit(one)
    return _ROW_KERNELS[k]


def residuals_and_jacobian(rows: Sequence[Row], free: Sequence[Free], theta, keys, *, temperature: float = 0.01,
                           rel_tol: float = 0.1, abs_floor: float = 1e-3):
    """Scaled residuals ``r (M,)`` at one point ``theta (D,)`` and their Jacobian ``G (M, F)`` w.r.t.
    the unit-box coordinates of the free numbers marked ``fit`` (forward mode), with the labels and
    ``(target, scale)`` of each residual."""
    labels, pieces = _pieces(rows, rel_tol, abs_floor)
    fit = tuple(bool(f.fit) for f in free)
    sub = [f for f in free if f.fit]
    u = jnp.asarray(_to_unit(sub, np.asarray(theta, float)[list(np.flatnonzero(fit))]))
    out = {}
    for i, r in enumerate(rows):
        if any(pc[0] == i for pc in pieces):
            fn = _row_kernel(r.cfg, temperature, tuple(free), fit)
            v, jac = fn(r.params, jnp.asarray(theta, float), u, keys)
            out[i] = (np.asarray(v), np.asarray(jac))
    res = np.asarray([(out[i][0][S.OBJECTIVES.index(m)] - y) / s for i, m, y, s in pieces])
    G = np.stack([out[i][1][S.OBJECTIVES.index(m), :] / s for i, m, y, s in pieces], axis=0)
    return res, G, labels, [(y, s) for _, _, y, s in pieces]


def _least_squares(rows, free, theta0, keys, opts: CalibrateOptions, log=None) -> dict:
    """One bounded trf run from ``theta0`` (the fitted numbers on their unit box)."""
    from scipy.optimize import least_squares

    fit_idx = np.flatnonzero([f.fit for f in free])
    sub = [free[j] for j in fit_idx]
    cache: dict = {}

    def theta_of(u):
        th = np.asarray(theta0, float).copy()
        th[fit_idx] = _to_value(sub, np.asarray(u, float))
        return th

    def both(u):
        key = tuple(np.asarray(u, float).tolist())
        if key not in cache:
            r, G, _, _ = residuals_and_jacobian(rows, free, theta_of(u), keys, temperature=opts.temperature,
                                                rel_tol=opts.rel_tol, abs_floor=opts.abs_floor)
            cache[key] = (np.where(np.isfinite(r), r, 1e6), np.where(np.isfinite(G), G, 0.0))
            if log is not None:
                log(f"    trf eval {len(cache)}: loss {float(np.sum(cache[key][0] ** 2)):.5g} at "
                    + ", ".join(f"{f.key}={v:.4g}" for f, v in zip(sub, theta_of(u)[fit_idx])))
        return cache[key]

    u0 = np.clip(_to_unit(sub, np.asarray(theta0, float)[fit_idx]), 0.0, 1.0)
    sol = least_squares(lambda u: both(u)[0], u0, jac=lambda u: both(u)[1],  # pyright: ignore[reportArgumentType]
                        bounds=(0.0, 1.0), method="trf", max_nfev=opts.max_nfev, x_scale=1.0)
    th = theta_of(sol.x)
    return dict(start=np.asarray(theta0, float).tolist(), fitted=th.tolist(), status=int(sol.status),
                message=str(sol.message), nfev=int(sol.nfev), njev=int(sol.njev or 0), cost=float(sol.cost),
                loss=float(2 * sol.cost), optimality=float(sol.optimality),
                active_bounds={f.key: int(a) for f, a in zip(sub, sol.active_mask)},
                evaluations=len(cache))


# --- the fit -------------------------------------------------------------------------------------


def _sobol(d: int, n: int, seed: int) -> np.ndarray:
    from scipy.stats import qmc

    m = int(np.log2(n))
    return qmc.Sobol(d, scramble=True, seed=seed).random_base2(m)  # pyright: ignore[reportCallIssue]


def _keys_disjoint(a, b) -> bool:
    ka = {tuple(np.asarray(jax.random.key_data(k)).tolist()) for k in a}
    kb = {tuple(np.asarray(jax.random.key_data(k)).tolist()) for k in b}
    return not (ka & kb)


def _mechanism_designs(free: Sequence[Free], mechanisms: Sequence[Mechanism], default, opts: CalibrateOptions):
    """Each mechanism's Sobol sub-design (its numbers over their box, the others at ``default``)
    and its rows' slice in the batched evaluation (after the defaults and the global design)."""
    mech_pts, mech_slices = [], []
    for q, mech in enumerate(mechanisms):
        idx = [next((j for j, f in enumerate(free) if f.key == k), None) for k in mech.keys]
        if any(j is None for j in idx):
            bad = [k for k, j in zip(mech.keys, idx) if j is None]
            raise ScenarioError("calibrate.mechanism", f"{mech.name}: {bad} are not free numbers; allowed: "
                                + ", ".join(f.key for f in free))
        idx = [int(j) for j in idx if j is not None]
        sub = [free[j] for j in idx]
        pts = np.tile(default, (opts.mechanism_points, 1))
        pts[:, idx] = _to_value(sub, _sobol(len(idx), opts.mechanism_points, opts.seed + 1 + q))
        mech_slices.append(slice(1 + opts.design + sum(len(p) for p in mech_pts),
                                 1 + opts.design + sum(len(p) for p in mech_pts) + len(pts)))
        mech_pts.append(pts)
    return mech_pts, mech_slices


def _check(rows, free, pts, held, labels, pieces, opts: CalibrateOptions, fit) -> dict:
    """The default and calibrated numbers ``pts`` on the fit seeds (``fit``: their residuals,
    values and standard errors) and on the held-out seeds (one batched call)."""
    rf, vf, sef = fit
    rh, vh, seh, uh = _residuals_at(rows, free, pts, held, pieces, opts.temperature, unpaired=True)
    return dict(
        fit_seeds=dict(seed=opts.seed, n=opts.seeds), held_out_seeds=dict(seed=opts.holdout_seed, n=opts.seeds),
        loss=dict(default_fit=float(np.sum(rf[0] ** 2)), calibrated_fit=float(np.sum(rf[1] ** 2)),
                  default_held_out=float(np.sum(rh[0] ** 2)), calibrated_held_out=float(np.sum(rh[1] ** 2))),
        values={lab: dict(target=y, default_fit=float(vf[0, m]), default_fit_se=float(sef[0, m]),
                          calibrated_fit=float(vf[1, m]), calibrated_fit_se=float(sef[1, m]),
                          default_held_out=float(vh[0, m]), default_held_out_se=float(seh[0, m]),
                          calibrated_held_out=float(vh[1, m]), calibrated_held_out_se=float(seh[1, m]),
                          default_held_out_unpaired=float(uh[0, m]), calibrated_held_out_unpaired=float(uh[1, m]))
                for m, (lab, (_, _, y, _)) in enumerate(zip(labels, pieces))},
    )


def _reach(free, mechanisms, mech_slices, labels, allpts, evaluated, opts: CalibrateOptions) -> list:
    """Reach per mechanism: each row's range over its sub-design, whether a point is within
    tolerance, and the point closest to the target (``evaluated``: residuals, values, errors)."""
    r_all, v_all, se_all = evaluated
    mech_rep = []
    for mech, sl in zip(mechanisms, mech_slices):
        rows_rep = {}
        for m, lab in enumerate(labels):
            vals = v_all[sl, m]
            k = int(np.argmin(np.abs(r_all[sl, m])))
            rows_rep[lab] = dict(min=float(vals.min()), max=float(vals.max()), reached=bool(np.any(np.abs(r_all[sl, m]) <= 1)),
                                 closest=float(vals[k]), closest_se=float(se_all[sl, m][k]),
                                 at={key: float(allpts[sl][k, next(i for i, f in enumerate(free) if f.key == key)])
                                     for key in mech.keys})
        mech_rep.append(dict(name=mech.name, keys=list(mech.keys), points=opts.mechanism_points, rows=rows_rep))
    return mech_rep


def _fit_starts(rows, free, design, Ld, keys, opts: CalibrateOptions, say):
    """Least squares from the ``opts.starts`` best design points: the design order, each start's
    record and the index of the best start."""
    order = np.argsort(np.where(np.isfinite(Ld), Ld, np.inf))
    starts = []
    for j in order[:opts.starts]:
        say(f"  start from design point {int(j)} (loss {Ld[j]:.5g})")
        st = _least_squares(rows, free, design[j], keys, opts, log=say)
        st["design_point"] = int(j)
        st["design_loss"] = float(Ld[j])
        starts.append(st)
    return order, starts, int(np.argmin([s["loss"] for s in starts]))


def calibrate(rows: Sequence[Row], free: Sequence[Free], opts: CalibrateOptions = CalibrateOptions(), *,
              mechanisms: Sequence[Mechanism] = (), log=None) -> dict:
    """Fit the free numbers to the rows' targets: global design, bounded least squares from the best
    design points, held-out check, tolerance set and reach per mechanism (module docstring).

    Returns:
        dict with ``free``, ``options``, ``design`` (points, values, losses), ``starts`` (per start:
        start, fitted, status, message, nfev, njev, cost, optimality, active bounds), ``best``,
        ``targets`` (label, target, scale, fitted value and its standard error, residual),
        ``check`` (loss of the default and calibrated numbers on the fit and the held-out seeds,
        paired and unpaired values), ``tolerance`` (design points within tolerance, the slice),
        ``mechanisms`` (reach per mechanism).
    """
    if not free:
        raise ScenarioError("--free", "give at least one free number")
    if not any(f.fit for f in free):
        raise ScenarioError("--free", "at least one free number must be fitted (fit = true)")
    if opts.relax:
        rows = [r._replace(cfg=dataclasses.replace(r.cfg, relax=True)) for r in rows]
    say = log or (lambda *_: None)
    D = len(free)
    labels, pieces = _pieces(rows, opts.rel_tol, opts.abs_floor)
    keys = seed_keys(opts.seed, opts.seeds)
    held = seed_keys(opts.holdout_seed, opts.seeds)
    if not _keys_disjoint(keys, held):
        raise ScenarioError("calibrate.holdout_seed", "the held-out keys overlap the fit keys")
    default = np.asarray([f.base for f in free])
    for f in free:
        if not f.lo <= f.base <= f.hi:
            say(f"  note: the default {f.key} = {f.base:g} lies outside its box [{f.lo:g}, {f.hi:g}]")

    # 1. one batched evaluation: the defaults, the global design, every mechanism's sub-design.
    U = _sobol(D, opts.design, opts.seed)
    design = _to_value(free, U)
    mech_pts, mech_slices = _mechanism_designs(free, mechanisms, default, opts)
    allpts = np.concatenate([default[None], design, *mech_pts], axis=0)
    say(f"  design: {len(allpts)} points x {opts.seeds} seeds x {len(rows)} rows")
    r_all, v_all, se_all, unp_all = _residuals_at(rows, free, allpts, keys, pieces, opts.temperature, unpaired=True)
    L_all = np.sum(r_all ** 2, axis=1)
    Ld = L_all[1:1 + opts.design]

    # 2. least squares from the best design points.
    order, starts, b = _fit_starts(rows, free, design, Ld, keys, opts, say)
    th = np.asarray(starts[b]["fitted"])

    # 3. default and calibrated numbers on the fit and the held-out seeds (one batched call each).
    pts = np.stack([default, th])
    rf, vf, sef, _ = _residuals_at(rows, free, pts, keys, pieces, opts.temperature, unpaired=True)
    check = _check(rows, free, pts, held, labels, pieces, opts, (rf, vf, sef))
    # Uncertainty: the design's tolerance set and the slice through the calibrated point.
    ok = np.all(np.abs(r_all[1:1 + opts.design]) <= 1.0, axis=1)
    tol: dict = dict(definition="design points (fit seeds) with every |scaled residual| <= 1 (within rel_tol of "
                          "its target); a tolerance set, not a confidence region",
               n_points=int(ok.sum()), n_design=opts.design,
               ranges={f.key: ([float(design[ok, j].min()), float(design[ok, j].max())] if ok.any() else None)
                       for j, f in enumerate(free)})
    tol["slice"] = tolerance_slice(rows, free, th, opts) if opts.slice_key else None
    mech_rep = _reach(free, mechanisms, mech_slices, labels, allpts, (r_all, v_all, se_all), opts)

    return dict(
        free=[dict(key=f.key, lo=f.lo, hi=f.hi, default=f.base, log=f.log, fit=f.fit) for f in free],
        options=dataclasses.asdict(opts),
        design=dict(points=design.tolist(), loss=Ld.tolist(), values=v_all[1:1 + opts.design].tolist(),
                    unpaired=unp_all[1:1 + opts.design].tolist(), labels=labels,
                    best=[int(j) for j in order[:opts.starts]]),
        starts=starts,
        best=dict(start=b, theta=th.tolist(), loss=float(starts[b]["loss"])),
        targets=[dict(label=lab, target=y, scale=s, fitted=float(vf[1, m]), fitted_se=float(sef[1, m]),
                      residual=float(rf[1, m]))
                 for m, (lab, (_, _, y, s)) in enumerate(zip(labels, pieces))],
        check=check,
        tolerance=tol,
        mechanisms=mech_rep,
    )


def tolerance_slice(rows: Sequence[Row], free: Sequence[Free], theta, opts: CalibrateOptions) -> dict:
    """The rows along ``opts.slice_key`` through ``theta`` (the other numbers held), on the fit seeds:
    ``slice_points`` values uniform in the number's scale over ``[slice_lo, slice_hi]`` (default:
    its bounds), each row's mean, standard error and whether it is within tolerance."""
    j = next((i for i, f in enumerate(free) if f.key == opts.slice_key), None)
    if j is None:
        raise ScenarioError("calibrate.slice_key", f"{opts.slice_key!r} is not a free number; allowed: "
                            + ", ".join(f.key for f in free))
    f = free[j]
    if (opts.slice_lo, opts.slice_hi) != (0.0, 0.0):
        f = f._replace(lo=opts.slice_lo, hi=opts.slice_hi)
    labels, pieces = _pieces(rows, opts.rel_tol, opts.abs_floor)
    grid = _to_value([f], np.linspace(0.0, 1.0, opts.slice_points)[:, None])[:, 0]
    spts = np.tile(np.asarray(theta, float), (opts.slice_points, 1))
    spts[:, j] = grid
    rs, vs, ses, _ = _residuals_at(rows, free, spts, seed_keys(opts.seed, opts.seeds), pieces, opts.temperature)
    within = np.abs(rs) <= 1.0
    return dict(key=opts.slice_key, lo=f.lo, hi=f.hi, values=grid.tolist(),
                fitted={lab: vs[:, m].tolist() for m, lab in enumerate(labels)},
                se={lab: ses[:, m].tolist() for m, lab in enumerate(labels)},
                within={lab: within[:, m].tolist() for m, lab in enumerate(labels)},
                loss=np.sum(rs ** 2, axis=1).tolist())
