r"""A Params for a Config: the declared defaults resolved and every number checked.

The declarations live in :mod:`jaxtvfc.params` (the bottom of the import graph); this module reads
them against a Config's structure. :func:`default_params` fills what a scenario leaves out
(derived defaults such as the detector threshold :math:`\chi` from its false-alarm rate, and
Assumption 5's start on the desired motion, :math:`x_0 = h(0)`, which needs
:mod:`jaxtvfc.trajectories`), and :func:`validate` checks bounds, finiteness, the cross-field rules
(``t_end > t_start``, keyframe order) and that the present edges of a masked graph stay connected
(:func:`jaxtvfc.config.check_components`, the one connectivity rule).
"""

from __future__ import annotations

import collections
import functools
import threading
from typing import Any

import jax
import jax.core
import jax.numpy as jnp
import numpy as np

import jaxtvfc.detector  # noqa: F401  (registers the built-in detector kinds)
import jaxtvfc.kinds as kinds
import jaxtvfc.trajectories as trajectories
from jaxtvfc.config import check_components
from jaxtvfc.errors import ScenarioError
from jaxtvfc.params import DECLS, Decl, Params, _NEVER, default_float_dtype, params_shapes

__all__ = ["default_params", "validate"]


def _matrix_default(value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    return arr * np.eye(n) if arr.ndim == 0 else (np.diag(arr) if arr.ndim == 1 else arr)


def _derived_defaults(cfg, base: dict) -> dict:
    """Defaults that depend on the structure or on other numbers (``Decl.default is None``)."""
    N, n = cfg.n_agents, cfg.dim
    out = {}
    if base.get("traj_amplitude") is None:
        out["traj_amplitude"] = np.array([-2.5, -2.4, 0.0][:n])
    if base.get("traj_times") is None:
        out["traj_times"] = np.array([0.0, 1.0])
    if base.get("formation_offsets") is None:
        ring = np.stack([np.cos(2 * np.pi * np.arange(N) / N), np.sin(2 * np.pi * np.arange(N) / N)], axis=1)
        offsets = np.zeros((1, N, n))
        offsets[0, :, :2] = ring
        out["formation_offsets"] = offsets
    if base.get("formation_times") is None:
        out["formation_times"] = np.array([[0.0, _NEVER]])
    if base.get("P0") is None:
        out["P0"] = base["R_gps"]
    if base.get("det_threshold") is None:  # the detector kind's own rule (jaxtvfc.kinds.DETECTORS)
        rule = kinds.detector_kind(cfg).default_threshold
        out["det_threshold"] = 1.0 if rule is None else rule(cfg, base)
    if base.get("kappa_g_max") is None:
        out["kappa_g_max"] = float(np.max(np.asarray(base["kappa_g"], dtype=float)))
    if base.get("plugin_numbers") is None:  # each plug-in number's declared default
        layout = kinds.plugin_layout(cfg)
        out["plugin_numbers"] = np.concatenate(
            [np.broadcast_to(np.asarray(s.decl.default, dtype=float), (s.size,)) for s in layout]) if layout else np.zeros(0)
    for name in ("x0", "v0", "xhat0"):  # zeros until the desired motion at t = 0 replaces them
        if base.get(name) is None:
            out[name] = np.zeros((N, n))
    return out


def _h0(cfg, p: Params):
    """``(h(0), ḣ(0))``: the desired motion and its velocity at t = 0."""
    return trajectories.desired(cfg, p, jnp.zeros((), p.x0.dtype))[:2]


@functools.lru_cache(maxsize=64)
def _desired_at_zero(cfg):
    """:func:`_h0` compiled once per Config (eager: ~45 ms a call)."""
    return jax.jit(functools.partial(_h0, cfg))


@functools.lru_cache(maxsize=64)
def _desired_reads(cfg, avals: tuple) -> tuple:
    """Indices of the Params leaves that :func:`_h0` reads (the others are dead inputs of its jaxpr)."""
    leaves = [jax.ShapeDtypeStruct(shape, dtype) for shape, dtype in avals]
    jaxpr = jax.make_jaxpr(functools.partial(_h0, cfg))(Params._make(leaves)).jaxpr
    used = {id(v) for e in jaxpr.eqns for v in e.invars} | {id(v) for v in jaxpr.outvars}
    return tuple(i for i, v in enumerate(jaxpr.invars) if id(v) in used)


_H0_CACHE: collections.OrderedDict = collections.OrderedDict()
_H0_CACHE_SIZE = 256
_H0_LOCK = threading.Lock()


def _desired_at_zero_cached(cfg, params: Params):
    """``(h(0), ḣ(0))``, memoized by the values of the leaves it reads: the builds of a sweep that
    vary only attack or gain numbers (the planner's probes, thousands of random draws) share one
    call instead of one jit dispatch each (~10 ms). The values are the jitted call's own."""
    avals = tuple((tuple(np.shape(x)), np.dtype(x.dtype)) for x in params)
    key = (cfg, avals, tuple(np.asarray(params[i]).tobytes() for i in _desired_reads(cfg, avals)))
    with _H0_LOCK:
        hit = _H0_CACHE.get(key)
        if hit is not None:
            _H0_CACHE.move_to_end(key)
            return hit
    hit = _desired_at_zero(cfg)(params)
    with _H0_LOCK:
        _H0_CACHE[key] = hit
        while len(_H0_CACHE) > _H0_CACHE_SIZE:
            _H0_CACHE.popitem(last=False)
    return hit


def _initial_state(cfg, params: Params, given: dict) -> Params:
    """Assumption 5: start on the desired motion, x0 = h(0), v0 = ḣ(0), x̂0 = x0, unless given."""
    # The desired motion reads neither the edge set nor the weights: one compile serves every
    # topology of one N (a sweep over 1,000 random graphs builds 1,000 Configs).
    motion_cfg = cfg.replace(edges=tuple((i, i + 1) for i in range(cfg.n_agents - 1)))
    h0, hd0 = _desired_at_zero_cached(motion_cfg, params._replace(edge_weights=params.edge_weights[:0]))
    x0 = params.x0 if given["x0"] else h0
    v0 = params.v0 if given["v0"] else hd0
    xhat0 = params.xhat0 if given["xhat0"] else x0
    return params._replace(x0=x0, v0=v0, xhat0=xhat0)


def default_params(cfg, dtype=None, *, check: bool = True, host: bool = False, **overrides: Any) -> Params:
    r"""Params with the declared defaults (the paper's simulation section), overridden by keyword.

    Defaults (each from its :class:`Decl`): :math:`\kappa_f = \kappa_g = 2`, :math:`\sigma = I`,
    unit weights, the 2-D lemniscate of the simulation section (amplitudes ``[-5/2, -12/5]``,
    period 15 s), one regular-polygon formation of radius 1 m, no attack, the experiments' noise
    (:math:`Q = 0.02^2 I`, :math:`R = (5\cdot10^{-4})^2 I`; NOTES item 6), :math:`\chi = 5`, tuning
    :math:`\gamma = 1, \sigma_\beta = 3, \chi_\beta = 0.5` from 10 s with bound
    :math:`\kappa_{g,\max} = \max\kappa_g`, :math:`\vartheta = 10, \alpha = 5`; agents start on
    the desired motion (Assumption 5: :math:`x_0 = h(0), \dot x_0 = \dot h(0), \hat x_0 = x_0`).
    Matrix fields accept a scalar (times I) or a diagonal; ``sigma`` also one matrix for every
    agent.

    Args:
        cfg: the static structure (only its sizes are read).
        dtype: float dtype of every leaf (default :func:`default_float_dtype`).
        check: run :func:`validate` on the result (a caller that changes leaves afterwards and
            validates then, like the scenario loader, passes ``False``).
        host: leaves as NumPy arrays instead of device arrays (a planner building thousands of
            variants skips the transfers; ``jit`` takes either).
        **overrides: any Params field, as array-likes (broadcast to its declared shape).

    Returns:
        A validated :class:`Params`.

    Raises:
        ScenarioError: an override has an unknown name, a wrong shape, or an invalid value.
    """
    dtype = dtype or default_float_dtype()
    np_dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype))
    unknown = set(overrides) - set(DECLS)
    if unknown:
        raise ScenarioError(sorted(unknown)[0], f"unknown parameter; allowed: {', '.join(Params._fields)}")
    base = {name: d.default for name, d in DECLS.items()}
    base.update(overrides)
    for name, d in DECLS.items():
        if d.form in ("matrix", "agent_matrix") and base[name] is not None:
            try:
                arr = np.asarray(base[name], dtype=float)
            except (TypeError, ValueError):
                continue  # reported below as "must be numeric"
            if arr.ndim <= 1:
                base[name] = _matrix_default(arr, cfg.dim)
    given = {name: base[name] is not None for name in ("x0", "v0", "xhat0")}
    base.update(_derived_defaults(cfg, base))
    K = int(np.shape(base["formation_offsets"])[0]) if np.ndim(base["formation_offsets"]) == 3 else 1
    M = int(np.shape(base["traj_times"])[0]) if np.ndim(base["traj_times"]) == 1 else 2
    shapes = params_shapes(cfg, K, M)
    leaves = {}
    for name in Params._fields:
        val = base[name]
        try:
            arr = np.asarray(val, dtype=float)
        except (TypeError, ValueError):
            raise ScenarioError(name, f"must be numeric, got {val!r}") from None
        want = shapes[name]
        if arr.shape != want:
            try:
                arr = np.broadcast_to(arr, want)
            except ValueError:
                raise ScenarioError(
                    name, f"has shape {arr.shape}, expected {want} (or broadcastable to it)"
                ) from None
        leaves[name] = np.asarray(arr, dtype=np_dtype)
    # One transfer of every leaf (a jnp.asarray per leaf costs ~0.1 ms of dispatch each: a sweep's
    # plan builds thousands of scenarios).
    params = Params(**leaves) if host else Params(*jax.device_put([leaves[name] for name in Params._fields]))
    params = _initial_state(cfg, params, given)
    if host:
        params = params._replace(**{n: np.asarray(getattr(params, n), np_dtype) for n in ("x0", "v0", "xhat0")})
    if check:
        validate(cfg, params)
    return params


def _psd(name: str, arr: np.ndarray, strict: bool = True) -> None:
    if not np.allclose(arr, arr.T, rtol=1e-9, atol=0.0):
        raise ScenarioError(name, "must be symmetric")
    w = np.linalg.eigvalsh(arr)
    if (strict and np.any(w <= 0)) or np.any(w < 0):
        raise ScenarioError(name, f"must be positive {'definite' if strict else 'semidefinite'}")


def _check_bounds(name: str, decl: Decl, arr: np.ndarray) -> None:
    flat = arr.reshape(-1)
    if np.isnan(flat).any() or (not decl.allow_inf and np.isinf(flat).any()):
        raise ScenarioError(name, "must be finite (no NaN or inf)")
    if decl.form in ("matrix", "agent_matrix"):
        return  # matrices: definiteness below, not elementwise bounds
    if decl.allowed is not None:
        bad = ~np.isin(flat, np.asarray(decl.allowed, dtype=float))
    else:
        bad = np.zeros(flat.shape, dtype=bool)
        if decl.lo is not None:
            bad |= flat <= decl.lo if decl.lo_open else flat < decl.lo
        if decl.hi is not None:
            bad |= flat >= decl.hi if decl.hi_open else flat > decl.hi
    for v in flat[bad][:1]:  # the declaration's own check words the message
        try:
            decl.check_value(name, float(v))
        except ScenarioError as err:
            if decl.allowed is not None:
                raise ScenarioError(name, f"must be {decl.bounds_text()} per agent") from None
            raise ScenarioError(name, err.message.rsplit(", got", 1)[0] + f", got {arr.tolist()}") from None


def validate(cfg, params: Params) -> None:
    """Check one scenario's numbers host-side (skipped for traced values).

    First every leaf against its declaration (shape, finiteness, bounds), then the rules that
    relate several numbers (attack windows, metric window, keyframe times, definiteness).

    Raises:
        ScenarioError: naming the first offending field (its Params name; the scenario loader
            renames it to the TOML key through the declaration).
    """
    leaves = params._asdict()
    if any(isinstance(v, jax.core.Tracer) for v in leaves.values()):
        return
    K = int(np.shape(params.formation_offsets)[0])
    M = int(np.shape(params.traj_times)[0])
    shapes = params_shapes(cfg, K, M)
    arrs = {}
    for name, val in leaves.items():
        arr = np.asarray(val, dtype=np.float64)
        if arr.shape != shapes[name]:
            raise ScenarioError(name, f"has shape {arr.shape}, expected {shapes[name]}")
        _check_bounds(name, DECLS[name], arr)
        arrs[name] = arr
    on = arrs["attack_on"] > 0
    late = on & (arrs["attack_t_end"] <= arrs["attack_t_start"])
    if np.any(late):
        i = int(np.nonzero(late)[0][0])
        raise ScenarioError(
            f"attack[agent {i + 1}].t_end",
            f"must be > t_start ({arrs['attack_t_start'][i]:g}), got {arrs['attack_t_end'][i]:g}",
        )
    _check_attack_structure(cfg, arrs, on)
    for slot in kinds.plugin_layout(cfg):  # each plug-in number against its own declaration
        _check_bounds(slot.decl.key.replace("attack[]", "attack[q]"), slot.decl,
                      arrs["plugin_numbers"][slot.offset:slot.offset + slot.size])
    if arrs["window"][1] <= arrs["window"][0]:
        raise ScenarioError("window", "must satisfy t0 < t1")
    if np.any(arrs["edge_weights"] <= 0):  # a masked graph: the present edges must stay connected
        present = [e for e, w in zip(cfg.edges, arrs["edge_weights"]) if w > 0]
        check_components("edge_weights", cfg.n_agents, present, "sensing graph of the present edges (weight > 0)")
    ft = arrs["formation_times"]
    if np.any(ft[:, 1] < ft[:, 0]) or np.any(ft[1:, 0] < ft[:-1, 1]):
        raise ScenarioError("formation_times", "keyframes need t_reach <= t_leave <= next keyframe's t_reach")
    if np.any(np.diff(arrs["traj_times"]) <= 0):
        raise ScenarioError("traj_times", "must be strictly increasing")
    sigmas = np.asarray(arrs["sigma"])
    bad = np.nonzero(np.any(np.linalg.eigvals(sigmas).real <= 0, axis=-1))[0]  # one call for all agents
    if bad.size:
        i = int(bad[0])
        who = "" if np.all(sigmas == sigmas[i]) else f" (agent {i + 1})"
        raise ScenarioError("sigma", f"must have eigenvalues with positive real part{who}")
    for name in ("R_gps", "R_rel", "P0"):
        _psd(name, arrs[name], strict=True)
    _psd("Q", arrs["Q"], strict=False)
    if cfg.isotropic_filter:
        for name in ("Q", "R_gps", "R_rel", "P0"):
            m = arrs[name]
            if not np.allclose(m, m[0, 0] * np.eye(cfg.dim), rtol=1e-12, atol=0.0):
                raise ScenarioError(
                    name,
                    "isotropic_filter = true needs a multiple of the identity; "
                    "set isotropic_filter = false for a general matrix",
                )


def _check_attack_structure(cfg, arrs: dict, on: np.ndarray) -> None:
    """The attack numbers that need machinery compiled in (Config flags) find it: never silently
    no attack. (The scenario loader sets the flags from the ``[[attack]]`` tables.)"""
    if np.any(on & (arrs["attack_walk_intensity"] > 0)) and not getattr(cfg, "attack_walk", False):
        raise ScenarioError("attack_walk_intensity", "a random walk needs Config.attack_walk = true (its noise stream)")
    if np.any(on & (arrs["attack_stealth_target"] > 0)) and not getattr(cfg, "attack_stealth", False):
        raise ScenarioError("attack_stealth_target", "a stealthy drift needs Config.attack_stealth = true")
    steps = np.rint(arrs["attack_delay"] / cfg.dt)
    L = int(getattr(cfg, "replay_buffer", 0))
    if np.any(on & (steps > 0) & (steps > L - 1)):
        need = int(np.max(np.where(on, steps, 0)))
        raise ScenarioError(
            "attack_delay", f"a replay of {need} steps needs Config.replay_buffer >= {need + 1}, got {L}")
    d = arrs["attack_stealth_dir"]
    if np.any(on & (arrs["attack_stealth_target"] > 0) & ~np.any(d != 0, axis=-1)):
        raise ScenarioError("attack_stealth_dir", "must not be the zero vector")
