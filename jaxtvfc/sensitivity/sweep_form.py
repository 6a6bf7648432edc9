r"""Derivatives over a sweep's grid: the sweep form of ``jaxtvfc sensitivity``.

``jaxtvfc sensitivity SPEC.toml --wrt KEY,KEY --objective NAME`` evaluates, at every row
(variant, draw) of a sweep spec, one objective :math:`J` of :mod:`jaxtvfc.sensitivity`, its
derivative w.r.t. each ``--wrt`` input and the elasticity :math:`d\log J / d\log p`, and writes
them as a sweep run directory (:mod:`jaxtvfc.sweep.store`): ``jaxtvfc table`` and
``jaxtvfc heatmap --metric 'dJ/d<input>'`` read it like any sweep's.

:math:`J` is a functional of the performance index :math:`I` (``eq:perf:index``) or of the tracking
error; the attack numbers enter through the deception formula (``eq:deception_attack``), the
gains through the control input (``eq:control:input``); the accept/reject of ``alg:1`` is the
switch where derivatives are one-sided (smoothness per objective and mode:
:mod:`jaxtvfc.sensitivity`).

**Kernel.** Per structure group of the plan (:func:`jaxtvfc.sweep.planner.plan`) one compiled
``jit(vmap(jacfwd | jacrev))`` of :func:`value_and_derivative`, a one-scenario function, over
the chunk's rows; the mode is picked as the scenario form picks it
(:func:`jaxtvfc.sensitivity.choose_mode`: forward for at most 8 scalar inputs, else reverse
with the scanned step checkpointed in nested segments). A key the spec also sweeps is fine:
the derivative is taken at each grid point.

**Inputs, at each row.** As the scenario form (:func:`jaxtvfc.sensitivity.resolve_keys`):
``attack[q].<name>`` is the row of the q-th ``[[attack]]`` table's agent (one input per axis
for ``bias``, ``rate``, ``direction``); any other key is one scalar :math:`p` scaling its whole
leaf, ``leaf0 * p / p0``, with :math:`p_0` the row's largest magnitude (the value itself for a
scalar leaf). Here :math:`p_0` is computed inside the kernel from the row's Params (traced), so
one kernel serves every grid point.

**Rows and noise** are the sweep's: the chunks run through the one chunk pipeline of
``jaxtvfc sweep`` (:mod:`jaxtvfc.sweep.pipeline`; only the kernel differs): group g's rows are
draw-major, chunks never span two draws under ``common`` noise (one key
:math:`\mathrm{fold\_in}(\mathrm{key}(seed), d)` per chunk) and row (v, d) has key
:math:`k_{d,v}` under ``independent`` noise (:func:`jaxtvfc.noise.draw_key`).
So a row's ``J`` is the objective of exactly the run the sweep's table row describes, and its
derivative is the scenario form's for that variant's scenario with that key. ``hash`` noise
(the engine's counter hash, no one-scenario form) is refused.

**Table** (``table.parquet``, one row per (variant, draw)): ``variant``, ``draw``, ``group``,
the swept keys and derived columns as a sweep table, the spec's metric columns (the hard
metrics of the same run, ``recovered`` and ``diverged`` always), then

* ``J``: the objective (its name is in the manifest's ``objective``);
* ``dJ/d<input>``: :math:`\partial J / \partial p` per scalar input, named by its label
  (``dJ/dattack[0].delta``, ``dJ/dattack[0].bias[1]``, ``dJ/dgains.kappa_g``);
* ``elasticity/<input>``: :math:`(\partial J/\partial p)\, p / J` (NaN where J = 0);
* ``p/<input>``: the input's value :math:`p` at that row.

**Central differences** (``check_fd``): at ``fd_points`` rows spread evenly over the table
(every row with ``fd_points = 0``), :math:`(J(p + h) - J(p - h)) / 2h` per input with the scenario
form's step (:func:`jaxtvfc.sensitivity.fd_step`), one ``jit(vmap(vmap))`` per group, written
to ``fd.parquet`` (``variant, draw, group, input, p, h, ad, fd, abs_err, rel_err``).

**Resume.** Chunk files are keyed by a run hash of the spec and the derivative's settings
(keys, objective, temperature, mode): a rerun with the same command runs only the missing
chunks; another spec or other settings in the same directory are refused, and so is a plain
sweep's directory (and ``jaxtvfc sweep`` refuses this one).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import threading
import time
from collections.abc import Sequence
from typing import Any, Optional

import numpy as np

from jaxtvfc import resources
from jaxtvfc._types import Array, Float, Int, Scalar, ScalarLike
from jaxtvfc.config import Config
from jaxtvfc.errors import ScenarioError, SweepError
from jaxtvfc.params import Params
from jaxtvfc.sensitivity.sweep_inputs import WrtInput, resolve_wrt, theta_of, with_theta
import jaxtvfc.sweep.pipeline as pipeline
import jaxtvfc.sweep.run as runmod
import jaxtvfc.sweep.session as session
import jaxtvfc.sweep.store as store
from jaxtvfc.sweep.planner import Plan, plan
from jaxtvfc.sweep.spec import SweepSpec

__all__ = [
    "FD_POINTS",
    "GradientResult",
    "WrtInput",
    "central_differences",
    "column_names",
    "estimate_memory",
    "is_derivative_column",
    "resolve_wrt",
    "run_gradients",
    "value_and_derivative",
]

FD_POINTS = 16
"""Rows checked by central differences by default (spread evenly over the table)."""

_KIND = "sensitivity"
_NOISE = ("common", "independent")  # the modes of NOISE_MODES that jaxtvfc.simulate's draws reproduce


def column_names(labels: Sequence[str]) -> list[str]:
    """The derivative columns of a table: ``J``, then ``dJ/d<l>``, ``elasticity/<l>``, ``p/<l>`` per label."""
    return (["J"] + [f"dJ/d{lab}" for lab in labels] + [f"elasticity/{lab}" for lab in labels]
            + [f"p/{lab}" for lab in labels])


def is_derivative_column(name: str) -> bool:
    """Whether a table column is a derivative or an elasticity (drawn with a diverging colour map)."""
    return name.startswith(("dJ/d", "elasticity/"))


def value_and_derivative(cfg: Config, params: Params, key, rows: Int[Array, " n_attack_keys"],
                         temperature: ScalarLike, *, inputs: tuple[WrtInput, ...], objective: str,
                         mode: str) -> tuple[Scalar, Float[Array, " m"], Float[Array, " m"], Any]:
    r"""One scenario's objective, its derivative w.r.t. the inputs, their values and its summary.

    Args:
        cfg, params, key: one scenario and its noise key (:func:`jaxtvfc.simulate_one`).
        rows: ``(n_attack_keys,)`` int: the agent row of each attack input.
        temperature: T of ``soft_min_index``.
        inputs: from :func:`resolve_wrt`.
        objective: a name of :data:`jaxtvfc.sensitivity.OBJECTIVES`.
        mode: ``"forward"`` (``jax.jacfwd``) or ``"reverse"`` (``jax.jacrev``, nested checkpoint).

    Returns:
        ``(J, dJ/dtheta (m,), theta (m,), summary)``.
    """
    import jax
    from jax import lax

    import jaxtvfc.sensitivity.derivatives as S

    idx = S.OBJECTIVES.index(objective)
    theta0 = lax.stop_gradient(theta_of(params, inputs, rows))
    ckpt = "nested" if mode == "reverse" else None

    def f(th):
        v, summary = S.run_objectives(cfg, with_theta(params, inputs, rows, th, theta0), key,
                                      temperature=temperature, checkpoint=ckpt, with_summary=True)
        return v[idx], (v[idx], summary)

    jac_fn = jax.jacfwd if mode == "forward" else jax.jacrev
    jac, (value, summary) = jac_fn(f, has_aux=True)(theta0)
    return value, jac, theta0, summary


def _objective_at(cfg, params, key, rows, theta, theta0, temperature, *, inputs, objective):
    import jaxtvfc.sensitivity.derivatives as S

    v = S.run_objectives(cfg, with_theta(params, inputs, rows, theta, theta0), key, temperature=temperature)
    return v[S.OBJECTIVES.index(objective)]


def _in_axes(varying: tuple[str, ...]):
    return Params._make(0 if n in varying else None for n in Params._fields)


@functools.lru_cache(maxsize=None)
def _kernel(cfg, varying: tuple[str, ...], shared_key: bool, inputs: tuple[WrtInput, ...], objective: str, mode: str):
    """The compiled ``jit(vmap(value_and_derivative))`` of one group (cached per static setting)."""
    import jax

    one = functools.partial(value_and_derivative, cfg, inputs=inputs, objective=objective, mode=mode)
    return jax.jit(jax.vmap(one, in_axes=(_in_axes(varying), None if shared_key else 0, 0, None)))




@functools.lru_cache(maxsize=None)
def _fd_kernel(cfg, varying: tuple[str, ...], inputs: tuple[WrtInput, ...], objective: str):
    """``jit(vmap over rows (vmap over perturbed inputs))`` of the objective alone."""
    import jax

    one = functools.partial(_objective_at, cfg, inputs=inputs, objective=objective)
    per_row = jax.vmap(one, in_axes=(None, None, None, 0, None, None))
    return jax.jit(jax.vmap(per_row, in_axes=(_in_axes(varying), 0, 0, 0, 0, None)))


# --- memory ------------------------------------------------------------------------------------------


def _tangent_factor(mode: str, n_in: int, n_steps: int) -> int:
    """Copies of a variant's working set the derivative needs: forward mode carries the primal and
    ``n_in`` tangents; reverse mode with nested checkpoints stores ~2 sqrt(K) carries plus one
    segment's step residuals (a generous 8 more)."""
    return 1 + n_in if mode == "forward" else 2 * math.isqrt(n_steps) + 8


def estimate_memory(pl: Plan, chunk_size: int, mode: str, n_in: int) -> int:
    """Estimated peak memory (bytes) of the derivative sweep: the sweep's model
    (:func:`jaxtvfc.sweep.run.plan_memory`, one kernel call at a time) with a variant's working
    set multiplied by the tangents (:func:`_tangent_factor`) and the table widened by the
    derivative columns."""
    rows = pl.n_variants * pl.spec.seeds
    return runmod.plan_memory(pl, chunk_size, 1, factor_fn=lambda g: _tangent_factor(mode, n_in, g.config.n_steps),
                              extra_host=rows * 8 * (1 + 3 * n_in) * 3).total


def _chunk_size(pl: Plan, mode: str, n_in: int, chunk_size: Optional[int], memory: Optional[int]) -> int:
    """``chunk_size`` if it fits the budget, else the largest that does (at most MAX_CHUNK).

    Raises:
        SweepError: on ``--chunk-size`` (it does not fit: names the largest that does) or
            ``--memory`` (not even one variant per chunk fits), with the estimate.
    """
    budget = resources.memory_budget(memory)
    fixed = estimate_memory(pl, 0, mode, n_in)
    per = estimate_memory(pl, 1, mode, n_in) - fixed
    fit = int((budget - fixed) // per)
    where = f"--memory {resources.format_size(budget)}" if memory is not None else \
        f"half the available memory ({resources.format_size(budget)})"
    if fit < 1:
        raise SweepError("--memory", f"the derivative sweep needs about {resources.format_size(fixed + per)} with one "
                         f"variant per chunk ({mode} mode, {n_in} input(s)), more than {where}")
    if chunk_size is not None:
        if int(chunk_size) < 1:
            raise SweepError("--chunk-size", f"must be >= 1, got {chunk_size}")
        need = estimate_memory(pl, int(chunk_size), mode, n_in)
        if need > budget:
            raise SweepError("--chunk-size", f"{chunk_size} needs about {resources.format_size(need)} ({mode} mode, "
                             f"{n_in} input(s)), more than {where}; use --chunk-size {fit} or less")
        return int(chunk_size)
    return min(fit, runmod.MAX_CHUNK)


# --- running ------------------------------------------------------------------------------------------


@dataclasses.dataclass
class GradientResult:
    """What :func:`run_gradients` did."""

    out: Any
    table: Any  # pandas.DataFrame
    fd: Any  # pandas.DataFrame of the central-difference check, or None
    mode: str
    checkpoint: Optional[str]
    labels: tuple[str, ...]
    n_chunks: int
    ran: int
    skipped: int
    wall_s: float
    chunk_size: int


def _run_hash(spec: SweepSpec, keys: Sequence[str], objective: str, temperature: float, mode: str) -> str:
    blob = json.dumps(dict(kind=_KIND, spec=spec.digest(), wrt=list(keys), objective=objective,
                           temperature=float(temperature), mode=mode), sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _run_chunk(ctx: pipeline.SweepContext, c: dict, inputs, rows: dict, objective: str, mode: str,
               temperature: float, labels: tuple[str, ...]):
    """One chunk of rows -> its table (the sweep's columns, then :func:`column_names`): the
    sweep's chunk pipeline (:mod:`jaxtvfc.sweep.pipeline`) with the derivative kernel."""
    import jax
    import jax.numpy as jnp

    inp = pipeline.chunk_inputs(ctx, c)
    g, n = inp.group, inp.n
    params = pipeline.shared_params(inp)
    dtype = params.x0.dtype
    fn = _kernel(g.config, tuple(g.varying), inp.noise == "common", inputs, objective, mode)
    value, jac, theta, summary = jax.device_get(
        fn(params, inp.key, jnp.asarray(rows[g.index][inp.local]), jnp.asarray(temperature, dtype)))
    value, jac, theta = np.asarray(value)[:n], np.asarray(jac)[:n], np.asarray(theta)[:n]
    with np.errstate(divide="ignore", invalid="ignore"):
        elast = jac * theta / np.where(value == 0, np.nan, value)[:, None]
    extra: dict[str, Any] = {"J": value}
    for j, lab in enumerate(labels):
        extra[f"dJ/d{lab}"] = jac[:, j]
    for j, lab in enumerate(labels):
        extra[f"elasticity/{lab}"] = elast[:, j]
    for j, lab in enumerate(labels):
        extra[f"p/{lab}"] = theta[:, j]
    return pipeline.chunk_frame(ctx, inp, summary._asdict(), extra)


def _fd_rows(n_rows: int, fd_points: int) -> np.ndarray:
    """Rows of the table checked by central differences: ``fd_points`` spread evenly (0: all)."""
    if fd_points <= 0 or fd_points >= n_rows:
        return np.arange(n_rows)
    return np.unique(np.round(np.linspace(0, n_rows - 1, fd_points)).astype(np.int64))


def central_differences(ctx: pipeline.SweepContext, table, inputs, rows: dict, objective: str, temperature: float,
                        labels: tuple[str, ...], fd_points: int = FD_POINTS):
    """Central differences at some rows of a finished derivative table, beside its derivatives.

    Returns:
        pandas DataFrame, one row per (table row, input): ``variant, draw, group, input, p, h,
        ad, fd, abs_err, rel_err`` (``rel_err = abs_err / max(|fd|, 1e-12)``).
    """
    import jax
    import jax.numpy as jnp
    import pandas as pd

    import jaxtvfc.sensitivity.derivatives as S

    sel = table.iloc[_fd_rows(len(table), fd_points)]
    m = len(labels)
    out = []
    for g in ctx.plan.groups:
        part = sel[sel["group"] == g.index]
        if part.empty:
            continue
        pos = {int(v): i for i, v in enumerate(g.variants)}
        local = np.array([pos[int(v)] for v in part["variant"]], dtype=np.int64)
        var, dr = part["variant"].to_numpy(np.int64), part["draw"].to_numpy(np.int64)
        inp = pipeline.row_inputs(ctx, g, local, dr)  # one key per row (rows span draws)
        params = pipeline.shared_params(inp)
        theta = part[[f"p/{lab}" for lab in labels]].to_numpy(float)  # (R, m)
        ad = part[[f"dJ/d{lab}" for lab in labels]].to_numpy(float)
        h = np.vectorize(S.fd_step)(theta) if theta.size else theta
        eye = np.eye(m)
        pert = np.concatenate([theta[:, None, :] + h[:, None, :] * eye, theta[:, None, :] - h[:, None, :] * eye],
                              axis=1)  # (R, 2m, m)
        fn = _fd_kernel(g.config, tuple(g.varying), inputs, objective)
        dtype = params.x0.dtype
        ys = np.asarray(jax.device_get(fn(params, inp.key, jnp.asarray(rows[g.index][local]),
                                          jnp.asarray(pert, dtype), jnp.asarray(theta, dtype),
                                          jnp.asarray(temperature, dtype))))
        fd = (ys[:, :m] - ys[:, m:]) / (2 * h)
        err = np.abs(ad - fd)
        for j, lab in enumerate(labels):
            out.append(pd.DataFrame(dict(
                variant=var, draw=dr, group=np.full(len(var), g.index, np.int64), input=lab, p=theta[:, j],
                h=h[:, j], ad=ad[:, j], fd=fd[:, j], abs_err=err[:, j],
                rel_err=err[:, j] / np.maximum(np.abs(fd[:, j]), 1e-12))))
    fd_table = pd.concat(out, ignore_index=True)
    order = {lab: i for i, lab in enumerate(labels)}
    return fd_table.sort_values(["variant", "draw", "input"], key=lambda s: s.map(order) if s.name == "input" else s,
                                kind="stable").reset_index(drop=True)


def _other_run(manifest: dict, run_hash: str, out) -> str:
    if manifest.get("kind") != _KIND:
        return f"{out} holds a sweep run, not a sensitivity run: pick another --out"
    return (f"{out} holds another sensitivity run (run hash {manifest.get('spec_hash')}, this run {run_hash}): the "
            "spec, an override, --wrt, --objective, --temperature or --mode changed. --force starts over (deleting "
            "its results), or pick another --out")


def _check_options(spec: SweepSpec, objective: str, mode: str, temperature) -> None:
    """Refuse an unknown objective or mode, a bad temperature, a noise mode without a one-scenario form."""
    import jaxtvfc.sensitivity.derivatives as S

    if objective not in S.OBJECTIVES:
        raise ScenarioError("--objective", f"unknown objective {objective!r}; allowed: {', '.join(S.OBJECTIVES)}")
    if mode not in ("auto", "forward", "reverse"):
        raise ScenarioError("--mode", f"unknown mode {mode!r}; allowed: auto, forward, reverse")
    if not (isinstance(temperature, (int, float)) and math.isfinite(temperature) and temperature > 0):
        raise ScenarioError("--temperature", f"must be a finite number > 0, got {temperature!r}")
    if spec.noise not in _NOISE:
        raise SweepError("sweep.noise", f"noise {spec.noise!r} has no one-scenario form to differentiate; "
                         f"allowed here: {', '.join(_NOISE)}")


def _fd_fields(fd, labels: tuple[str, ...]) -> dict:
    """The manifest's record of the central-difference check."""
    return dict(file="fd.parquet", rows=int(fd[["variant", "draw"]].drop_duplicates().shape[0]),
                max_rel_err={lab: float(fd.loc[fd["input"] == lab, "rel_err"].max()) for lab in labels})


def run_gradients(
    spec: SweepSpec,
    out,
    wrt: Sequence[str],
    objective: str,
    *,
    temperature: float = 0.01,
    mode: str = "auto",
    chunk_size: Optional[int] = None,
    memory: Optional[int] = None,
    force: bool = False,
    csv: bool = False,
    check_fd: bool = False,
    fd_points: int = FD_POINTS,
    stop: Optional[threading.Event] = None,
    command: Optional[Sequence[str]] = None,
    overrides: Sequence[str] = (),
    max_chunks: Optional[int] = None,
) -> GradientResult:
    """Run (or resume) the derivative sweep of ``spec`` into ``out`` (see the module docstring):
    the session of :func:`jaxtvfc.sweep.run.run_table` with the derivative kernel.

    Args:
        spec: the checked spec.
        out: the run directory.
        wrt: scenario keys to differentiate w.r.t.
        objective: one of :data:`jaxtvfc.sensitivity.OBJECTIVES`.
        temperature: T of ``soft_min_index``.
        mode: ``"auto"`` (:func:`jaxtvfc.sensitivity.choose_mode`), ``"forward"`` or ``"reverse"``.
        chunk_size, memory: rows per chunk (default: the largest that fits ``memory`` bytes, by
            default half the available memory).
        force, csv: start over (deleting a previous run in ``out``); also write ``table.csv``.
        check_fd, fd_points: the central-difference check at ``fd_points`` rows (0: all), ``fd.parquet``.
        stop, command, overrides, max_chunks: as :func:`jaxtvfc.sweep.run.run_sweep`'s.

    Returns:
        :class:`GradientResult`.

    Raises:
        ScenarioError: a bad ``--wrt`` key or ``--objective`` (naming it and the allowed ones).
        SweepError: ``out`` holds another run, or the job does not fit the memory budget.
        jaxtvfc.sweep.session.Interrupted: ``stop`` was set, ``max_chunks`` reached or a
            ``KeyboardInterrupt`` arrived (finished chunks are kept).
    """
    import jaxtvfc.sensitivity.derivatives as S

    t0 = time.perf_counter()  # the checks first, then the directory, then the plan
    _check_options(spec, objective, mode, temperature)
    keys, rd = list(wrt), store.RunDir(out)
    run_hash = _run_hash(spec, keys, objective, temperature, mode)
    manifest = session.open_run(rd, run_hash, force=force, chunk_size=chunk_size,
                                other_run=lambda m: _other_run(m, run_hash, out))
    pl = plan(spec)
    inputs, rows = resolve_wrt(pl, keys)
    labels = tuple(lab for k in inputs for lab in k.labels)
    used = S.choose_mode(len(labels), 1) if mode == "auto" else mode
    ckpt = "nested" if used == "reverse" else None
    K = int(manifest["chunk_size"]) if manifest is not None else _chunk_size(pl, used, len(labels), chunk_size, memory)
    ctx = pipeline.SweepContext.build(spec, K, pl)
    sens = dict(objective=objective, wrt=keys, inputs=list(labels), mode=used, checkpoint=ckpt,
                temperature=float(temperature), columns=column_names(labels), fd=None)
    manifest = session.begin(rd, manifest, pipeline.chunk_records(ctx), lambda: rd.write_spec(spec, spec.text) or (
        runmod.new_manifest(spec, pl, ctx, command, overrides, command="sensitivity", spec_hash=run_hash,
                            sweep_spec_hash=spec.digest(), kind=_KIND, sensitivity=sens)))

    def finish(table) -> dict:
        if not check_fd:
            return {}
        box["fd"] = fd = central_differences(ctx, table, inputs, rows, objective, temperature, labels, fd_points)
        store.write_parquet(rd.path / "fd.parquet", fd, dict(spec_hash=run_hash, kind=_KIND))
        return dict(sensitivity={**manifest["sensitivity"], "fd": _fd_fields(fd, labels)})

    box: dict[str, Any] = {"fd": None}  # the check's table, for the result
    meta = dict(spec_hash=run_hash, name=spec.name, seed=spec.seed, noise=spec.noise, kind=_KIND,
                objective=objective, precision=manifest["precision"], jaxtvfc=manifest["versions"]["jaxtvfc"])
    res = runmod.run_table(ctx, rd, manifest, run_hash,
                           lambda ctx, c: _run_chunk(ctx, c, inputs, rows, objective, used, temperature, labels),
                           table_meta=meta, csv=csv, devices=1, stop=stop, max_chunks=max_chunks, finish=finish)
    return GradientResult(rd.path, res.table, box["fd"], used, ckpt, labels, res.n_chunks, res.ran, res.skipped,
                          time.perf_counter() - t0, K)
