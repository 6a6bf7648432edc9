r"""The scenario form of the sensitivity: one objective's value, derivatives, elasticities and
their intervals over noise draws at one scenario, with an optional central-difference check.

:func:`local_sensitivity` is what ``jaxtvfc sensitivity SCENARIO.toml --wrt KEY,KEY`` computes
(the sweep form, at every row of a sweep, is :mod:`jaxtvfc.sensitivity.sweep_form`). For the
scalar inputs :math:`p` of the keys (:func:`~jaxtvfc.sensitivity.derivatives.resolve_keys`) and
``seeds`` noise draws :math:`s` (:func:`jaxtvfc.engine.seed_keys`, the engine's Monte Carlo keys)
it reports per input

* the derivative :math:`\partial J_s / \partial p` (forward or reverse mode,
  :func:`~jaxtvfc.sensitivity.derivatives.choose_mode`; reverse mode checkpoints the scan),
* the elasticity :math:`(\partial J_s/\partial p)\,p / J_s`,
* their means over the draws with the 95 % Student-t interval of the mean
  (:func:`jaxtvfc.tables.mean_interval`; one draw: the value itself),
* with ``check_fd``, the central difference :math:`(J(p + h) - J(p - h)) / 2h` (step
  :func:`~jaxtvfc.sensitivity.derivatives.fd_step`) and its worst relative error over the draws.

The compiled kernels are kept per scenario (:func:`_kernel`): a second call on the same scenario
(e.g. another ``--seeds`` or the Sobol command's centre point again) compiles nothing, and the
closed loop is traced once per compile (the value comes out of the same pass as the Jacobian,
``has_aux``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxtvfc.config import Config, Params
from jaxtvfc.errors import ScenarioError
import jaxtvfc.sensitivity.derivatives as S

__all__ = ["InputRow", "LocalOptions", "LocalReport", "format_report", "local_sensitivity"]

MODES = ("auto", "forward", "reverse")


@dataclasses.dataclass(frozen=True)
class LocalOptions:
    """Options of :func:`local_sensitivity` (the flags of ``jaxtvfc sensitivity SCENARIO``).

    Attributes:
        objective: one of :data:`~jaxtvfc.sensitivity.derivatives.OBJECTIVES`.
        seeds: noise draws (``engine.seed_keys(seed, seeds)``; a noiseless scenario uses one).
        seed: the master seed of the draws.
        check_fd: also central differences of every input at every draw.
        temperature: T of ``soft_min_index`` (> 0).
        mode: ``"auto"`` (:func:`~jaxtvfc.sensitivity.derivatives.choose_mode`), ``"forward"`` or ``"reverse"``.

    Raises:
        ScenarioError: on the flag of a value outside its range (``--objective``, ``--seeds``,
            ``--seed``, ``--temperature``, ``--mode``).
    """

    objective: str = "restoration_window"
    seeds: int = 1
    seed: int = 0
    check_fd: bool = False
    temperature: float = 0.01
    mode: str = "auto"

    def __post_init__(self):
        S.check_objective(self.objective)
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ScenarioError("--seeds", f"must be an integer >= 1, got {self.seeds!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ScenarioError("--seed", f"must be an integer >= 0, got {self.seed}")
        if not (math.isfinite(self.temperature) and self.temperature > 0):
            raise ScenarioError("--temperature", f"must be a finite number > 0, got {self.temperature!r}")
        if self.mode not in MODES:
            raise ScenarioError("--mode", f"must be one of {', '.join(MODES)}, got {self.mode!r}")


class InputRow(NamedTuple):
    """One scalar input's row of a :class:`LocalReport` (means and 95 % intervals over the draws).

    The ``fd*`` fields are ``None`` without ``check_fd``.
    """

    input: str
    p: float
    derivative: float
    derivative_lo: float
    derivative_hi: float
    elasticity: float
    elasticity_lo: float
    elasticity_hi: float
    fd: Optional[float] = None
    fd_step: Optional[float] = None
    fd_rel_err: Optional[float] = None
    fd_abs_err: Optional[float] = None

    def to_json(self) -> dict:
        """The row as JSON values (the ``fd*`` fields only when computed)."""
        return {k: v for k, v in self._asdict().items() if v is not None or not k.startswith("fd")}


class LocalReport(NamedTuple):
    """What :func:`local_sensitivity` measured (field order: the JSON report's).

    Attributes:
        objective, mode, checkpoint: the objective, the AD mode used, reverse mode's checkpointing.
        n_inputs, seeds: scalar inputs and noise draws.
        value, value_lo, value_hi: the objective's mean over the draws and its 95 % interval.
        wall_s: seconds of the derivative pass (compile included; not part of :meth:`to_json`).
        rows: one :class:`InputRow` per scalar input.
        scenario, temperature, relax: the scenario's name, T, ``Config.relax``.
    """

    objective: str
    mode: str
    checkpoint: Optional[str]
    n_inputs: int
    seeds: int
    value: float
    value_lo: float
    value_hi: float
    wall_s: float
    rows: tuple[InputRow, ...]
    scenario: str
    temperature: float
    relax: bool

    def to_json(self, wall: bool = True) -> dict:
        """The report as JSON values; ``wall=False`` leaves out ``wall_s`` (a rerun that computes
        the same numbers then writes the same bytes)."""
        out = self._asdict()
        out["rows"] = [r.to_json() for r in self.rows]
        if not wall:
            del out["wall_s"]
        return out


def _interval(x):
    """Mean and 95 % interval of the mean over draws (axis 0); a single draw: (x, x, x)."""
    from jaxtvfc.tables import mean_interval

    x = np.asarray(x, dtype=float)
    if x.shape[0] < 2:
        m = x.mean(0)
        return m, m, m
    return mean_interval(x, 0.95, 0)


def _fingerprint(tree) -> tuple:
    """A hashable digest of a pytree's leaves (dtype, shape, bytes): equal numbers, equal key."""
    return tuple((str(np.asarray(x).dtype), np.shape(x), np.asarray(x).tobytes()) for x in jax.tree_util.tree_leaves(tree))


_KERNELS: OrderedDict = OrderedDict()
_MAX_KERNELS = 8
"""Compiled kernels of the latest scenarios (least recently used dropped first)."""


def _kernel(kind: str, cfg: Config, params: Params, inputs: Sequence[S.KeyInput], objective: str,
            temperature: float, mode: str, checkpoint: Optional[str]):
    r"""The jitted kernel ``kind`` of one scenario, built once per (structure, numbers).

    ``"derivatives"``: ``(theta (n_in,), keys (S,)) -> (J (S,), dJ/dtheta (S, n_in))``, the value
    from the same pass as the Jacobian (``has_aux``: the closed loop is traced once).
    ``"values"``: ``(thetas (P, n_in), keys (S,)) -> J (P, S)`` (the central differences' runs).

    The scenario's Params and the inputs' base values are compiled in as constants, as the
    committed results were computed: passed as arguments instead, XLA folds fewer of them and the
    last bits of the derivatives move (measured on the README study: 1e-15 relative). So a call
    with the same scenario reuses the kernel and a call with other numbers compiles one.
    """
    key = (kind, cfg, tuple(k._replace(value=None) for k in inputs), objective, float(temperature), mode,
           checkpoint, _fingerprint(params), _fingerprint([k.value for k in inputs]))
    fn = _KERNELS.get(key)
    if fn is not None:
        _KERNELS.move_to_end(key)
        return fn

    def f(theta, k):
        p = S.apply_inputs(params, inputs, theta)
        return getattr(S.run_objectives(cfg, p, k, temperature=temperature, checkpoint=checkpoint), objective)

    if kind == "derivatives":
        def one(theta, k):
            def with_value(th):
                v = f(th, k)
                return v, v

            jac, val = (jax.jacfwd if mode == "forward" else jax.jacrev)(with_value, has_aux=True)(theta)
            return val, jac

        fn = jax.jit(jax.vmap(one, in_axes=(None, 0)))
    else:
        fn = jax.jit(jax.vmap(jax.vmap(f, in_axes=(None, 0)), in_axes=(0, None)))
    _KERNELS[key] = fn
    while len(_KERNELS) > _MAX_KERNELS:
        _KERNELS.popitem(last=False)
    return fn


def _central_differences(cfg, params, inputs, th, keys, opts, ckpt):
    hs = np.array([S.fd_step(v) for v in th])
    n_in = th.size
    pert = np.concatenate([th[None] + np.diag(hs), th[None] - np.diag(hs)])
    fn = _kernel("values", cfg, params, inputs, opts.objective, opts.temperature, "", ckpt)
    ys = np.asarray(jax.device_get(fn(jnp.asarray(pert), keys)))  # (2 n_in, S)
    return ((ys[:n_in] - ys[n_in:]) / (2 * hs[:, None])).T, hs  # (S, n_in)


def _rows(labels, th, grads, elast, fd, hs) -> tuple[InputRow, ...]:
    rows = []
    for j, lab in enumerate(labels):
        d, d_lo, d_hi = _interval(grads[:, j])
        e, e_lo, e_hi = _interval(elast[:, j])
        extra = {}
        if fd is not None:
            err = np.abs(grads[:, j] - fd[:, j])
            scale = np.maximum(np.abs(fd[:, j]), 1e-12)
            extra = dict(fd=float(fd[:, j].mean()), fd_step=float(hs[j]), fd_rel_err=float(np.max(err / scale)),
                         fd_abs_err=float(np.max(err)))
        rows.append(InputRow(lab, float(th[j]), float(d), float(d_lo), float(d_hi), float(e), float(e_lo),
                             float(e_hi), **extra))
    return tuple(rows)


def local_sensitivity(doc: dict, sc, keys: Sequence[str], opts: LocalOptions = LocalOptions()) -> LocalReport:
    """Value, derivative, elasticity (and central differences) of one objective per scalar input.

    Args:
        doc: the scenario document (its ``[[attack]]`` tables name the attacked rows).
        sc: the built scenario (``cfg``, ``params``, ``name``, ``seed``).
        keys: dotted scenario keys (``attack[0].bias``, ``gains.kappa_g``, a plug-in's number).
        opts: the objective, draws, mode and check.

    Raises:
        ScenarioError: on a key that is not a differentiable number (naming the allowed keys).
    """
    from jaxtvfc.engine import seed_keys

    cfg: Config = sc.config
    p0: Params = sc.params
    inputs = S.resolve_keys(doc, p0, keys, cfg=cfg)
    theta0 = jnp.concatenate([jnp.asarray(k.value, p0.x0.dtype) for k in inputs])
    n_in = int(theta0.size)
    used = S.choose_mode(n_in, 1) if opts.mode == "auto" else opts.mode
    ckpt = "nested" if used == "reverse" else None
    k_seeds = opts.seeds if cfg.noise else 1
    rng = seed_keys(opts.seed, k_seeds)
    t0 = time.perf_counter()
    fn = _kernel("derivatives", cfg, p0, inputs, opts.objective, opts.temperature, used, ckpt)
    vals, grads = jax.device_get(fn(theta0, rng))
    wall = time.perf_counter() - t0
    vals, grads = np.asarray(vals), np.asarray(grads)  # (S,), (S, n_in)
    th = np.asarray(theta0)
    elast = grads * th[None, :] / np.where(vals == 0, np.nan, vals)[:, None]
    fd, hs = _central_differences(cfg, p0, inputs, th, rng, opts, ckpt) if opts.check_fd else (None, None)
    labels = [lab for k in inputs for lab in k.labels]
    m, lo, hi = _interval(vals)
    return LocalReport(opts.objective, used, ckpt, n_in, int(k_seeds), float(m), float(lo), float(hi), wall,
                       _rows(labels, th, grads, elast, fd, hs), sc.name, opts.temperature,
                       bool(getattr(cfg, "relax", False)))


def format_report(rep: LocalReport) -> str:
    """The report as a Markdown table (the head line: the value, its interval, the mode, the wall time)."""
    ci = rep.seeds > 1
    head = f"{rep.objective} = {rep.value:.6g}"
    if ci:
        head += f" [{rep.value_lo:.6g}, {rep.value_hi:.6g}] (95 %, {rep.seeds} seeds)"
    head += f"; {rep.mode} mode" + (f", checkpoint={rep.checkpoint}" if rep.checkpoint else "")
    head += f", {rep.n_inputs} inputs, {rep.wall_s:.1f} s"
    cols = ["input", "p", "dJ/dp", "d log J / d log p"]
    has_fd = rep.rows[0].fd is not None
    if has_fd:
        cols += ["central FD", "rel. err"]
    lines = [head, "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rep.rows:
        d = f"{r.derivative:.6g}"
        e = f"{r.elasticity:.4g}"
        if ci:
            d += f" [{r.derivative_lo:.4g}, {r.derivative_hi:.4g}]"
            e += f" [{r.elasticity_lo:.3g}, {r.elasticity_hi:.3g}]"
        cells = [f"`{r.input}`", f"{r.p:.4g}", d, e]
        if has_fd:
            cells += [f"{r.fd:.6g}", f"{r.fd_rel_err:.1e}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
