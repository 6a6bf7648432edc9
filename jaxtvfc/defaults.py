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

import functools
from collections.abc import Callable, Mapping
from typing import Any, Optional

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


def _ring_offsets(cfg, v) -> np.ndarray:
    N, n = cfg.n_agents, cfg.dim
    ring = np.stack([np.cos(2 * np.pi * np.arange(N) / N), np.sin(2 * np.pi * np.arange(N) / N)], axis=1)
    offsets = np.zeros((1, N, n))
    offsets[0, :, :2] = ring
    return offsets


def _default_threshold(cfg, v):
    rule = kinds.detector_kind(cfg).default_threshold  # the detector kind's own rule (jaxtvfc.kinds.DETECTORS)
    return 1.0 if rule is None else rule(cfg, v)


def _plugin_defaults(cfg, v) -> np.ndarray:
    layout = kinds.plugin_layout(cfg)  # each plug-in number's declared default
    return np.concatenate([np.broadcast_to(np.asarray(s.decl.default, dtype=float), (s.size,))
                           for s in layout]) if layout else np.zeros(0)


DERIVED: dict[str, Callable] = {
    "traj_amplitude": lambda cfg, v: np.array([-2.5, -2.4, 0.0][:cfg.dim]),
    "traj_times": lambda cfg, v: np.array([0.0, 1.0]),
    "formation_offsets": _ring_offsets,
    "formation_times": lambda cfg, v: np.array([[0.0, _NEVER]]),
    "P0": lambda cfg, v: v["R_gps"],
    "det_threshold": _default_threshold,
    "kappa_g_max": lambda cfg, v: float(np.max(np.asarray(v["kappa_g"], dtype=float))),
    "plugin_numbers": _plugin_defaults,
}
"""The defaults that depend on the structure or on other numbers (``Decl.default is None``), in
order: leaf -> ``(cfg, numbers) -> value``, one scenario's rule (``numbers`` maps every leaf
known so far to its value). A batch of scenarios applies the same rule row by row
(:func:`resolve`), so a new derived default is one entry here. ``x0``, ``v0`` and ``xhat0``
(Assumption 5: the desired motion at t = 0) are the motion rule, :func:`_h0`."""

_MOTION = ("x0", "v0", "xhat0")


def _h0(cfg, p: Params):
    """``(h(0), ḣ(0))``: the desired motion and its velocity at t = 0."""
    return trajectories.desired(cfg, p, jnp.zeros((), p.x0.dtype))[:2]


def _motion_cfg(cfg):
    """The desired motion reads neither the edge set nor the weights: one compile serves every
    topology of one N (a sweep over 1,000 random graphs builds 1,000 Configs)."""
    return cfg.replace(edges=tuple((i, i + 1) for i in range(cfg.n_agents - 1)))


@functools.lru_cache(maxsize=64)
def _desired_at_zero(cfg):
    """:func:`_h0` compiled once per Config (eager: ~45 ms a call)."""
    return jax.jit(functools.partial(_h0, cfg))


@functools.lru_cache(maxsize=64)
def _desired_at_zero_rows(cfg, axes: tuple):
    """:func:`_h0` vmapped over the rows of the leaves whose ``axes`` entry is 0, compiled once."""
    return jax.jit(jax.vmap(functools.partial(_h0, cfg), in_axes=(Params(*axes),)))


class _Row(Mapping):
    """Row ``r`` of a batch of numbers, recording which leaves a rule reads."""

    def __init__(self, values: dict, batched: set, r: int):
        self._values, self._batched, self._r, self.read = values, batched, r, set()

    def __getitem__(self, name):
        self.read.add(name)
        x = self._values[name]
        return x[self._r] if name in self._batched else x

    def __iter__(self):
        return iter(self._values)

    def __len__(self):
        return len(self._values)


def _row_keys(values: dict, names, B: int) -> np.ndarray:
    """Each row's bits over the batched leaves ``names``, as an integer matrix ``(B, width)``."""
    cols = [np.ascontiguousarray(np.asarray(values[k], dtype=np.float64)).reshape(B, -1).view(np.int64)
            for k in sorted(names)]
    return np.concatenate(cols, axis=1) if cols else np.zeros((B, 0), dtype=np.int64)


def _rows_of(rule, cfg, values: dict, batched: set, B: int):
    """``rule`` (one scenario's) on every row of a batch: called once per distinct combination of
    the batched numbers it reads (the leaves it reads are recorded, so it lists none); returns
    ``(value, batched?)``."""
    reads: set = set()
    while True:
        _, first, inverse = np.unique(_row_keys(values, reads, B), axis=0, return_index=True, return_inverse=True)
        outs, seen = [], set()
        for r in first:
            row = _Row(values, batched, int(r))
            outs.append(np.asarray(rule(cfg, row), dtype=float))
            seen |= row.read & batched
        if seen <= reads:
            break
        reads |= seen
    if not reads:
        return outs[0], False
    return np.stack(outs)[np.asarray(inverse).reshape(-1)], True


def resolve(cfg, given: dict, *, dtype=None, rows: Optional[int] = None, batched=frozenset(),
            offset=None) -> dict:
    r"""Every leaf of one scenario (or of a batch of ``rows`` scenarios) from the given ones.

    The given leaves (float64, at their declared shapes; those in ``batched`` with a leading
    axis of ``rows``) are kept; every other leaf gets its declared default, a derived one by its
    :data:`DERIVED` rule, row by row; ``x0``, ``v0`` start on the desired motion (Assumption 5,
    :math:`x_0 = h(0), \dot x_0 = \dot h(0)`, the batch through ``vmap`` of the same function)
    moved by ``offset`` (``initial.offset``, when given), and ``xhat0 = x0`` unless given.

    Returns:
        leaf -> NumPy array in ``dtype`` (a leading ``rows`` axis on the batched ones; the set of
        batched leaves is ``{n for n, a in out.items() if n in out["__batched__"]}``, returned
        under the key ``"__batched__"``).
    """
    np_dtype = np.dtype(jax.dtypes.canonicalize_dtype(dtype or default_float_dtype()))
    batched = set(batched)
    values = dict(given)
    for name, d in DECLS.items():  # the declared constants first: a derived rule may read any of them
        if name not in values and d.default is not None:
            values[name] = _matrix_default(d.default, cfg.dim) if d.form in ("matrix", "agent_matrix") else d.default
    for name in _MOTION:
        values.setdefault(name, np.zeros((cfg.n_agents, cfg.dim)))  # until the motion rule below
    for name in DERIVED:
        if name in values:
            continue
        if rows is None:
            values[name] = DERIVED[name](cfg, values)
        else:
            values[name], is_batched = _rows_of(DERIVED[name], cfg, values, batched, rows)
            if is_batched:
                batched.add(name)
    K = int(np.shape(values["formation_offsets"])[0 if "formation_offsets" not in batched else 1])
    M = int(np.shape(values["traj_times"])[0 if "traj_times" not in batched else 1])
    shapes = _shapes(cfg, K, M)
    out = {}
    for name in Params._fields:
        want = ((rows,) if name in batched else ()) + shapes[name]
        a = np.asarray(values[name], dtype=float)
        out[name] = np.asarray(a if a.shape == want else np.broadcast_to(a, want), np_dtype)
    motion = Params(**{n: out[n] for n in Params._fields})._replace(edge_weights=np.zeros(0, np_dtype))
    if rows is None:
        h0, hd0 = (np.asarray(a, np_dtype) for a in _desired_at_zero(_motion_cfg(cfg))(motion))
    else:
        axes = tuple(0 if n in batched and n != "edge_weights" else None for n in Params._fields)
        h0, hd0 = (np.asarray(a, np_dtype) for a in _desired_at_zero_rows(_motion_cfg(cfg), axes)(motion))
        batched |= {"x0", "v0"} - set(given)
    x0 = out["x0"] if "x0" in given else h0
    if offset is not None:  # the file's offset moves x0 (given or not), in float64
        x0 = np.asarray((np.asarray(given["x0"], dtype=float) if "x0" in given else np.asarray(x0, dtype=float))
                        + offset, np_dtype)
        if np.ndim(offset) == 3:  # (rows, 1, n)
            batched.add("x0")
    out["x0"] = x0
    out["v0"] = out["v0"] if "v0" in given else hd0
    if "xhat0" not in given:
        out["xhat0"] = x0
        batched.discard("xhat0")
        if "x0" in batched:
            batched.add("xhat0")
    out["__batched__"] = frozenset(batched)
    return out


@functools.lru_cache(maxsize=256)
def _shapes(cfg, K: int, M: int) -> dict:
    """:func:`jaxtvfc.params.params_shapes`, once per structure (a plan reads thousands of points)."""
    return params_shapes(cfg, K, M)


def given_leaves(cfg, overrides: dict) -> dict:
    """The leaves a scenario gives, as float64 arrays at their declared shapes (a matrix as a
    scalar times I or a diagonal; a value broadcast to its shape).

    Raises:
        ScenarioError: an unknown name, a value that is not numeric or has a wrong shape.
    """
    unknown = set(overrides) - set(DECLS)
    if unknown:
        raise ScenarioError(sorted(unknown)[0], f"unknown parameter; allowed: {', '.join(Params._fields)}")
    base = {k: v for k, v in overrides.items() if v is not None}
    for name, val in base.items():
        if DECLS[name].form in ("matrix", "agent_matrix"):
            try:
                arr = np.asarray(val, dtype=float)
            except (TypeError, ValueError):
                continue  # reported below as "must be numeric"
            if arr.ndim <= 1:
                base[name] = _matrix_default(arr, cfg.dim)
    fo, tt = base.get("formation_offsets"), base.get("traj_times")
    K = int(np.shape(fo)[0]) if fo is not None and np.ndim(fo) == 3 else 1
    M = int(np.shape(tt)[0]) if tt is not None and np.ndim(tt) == 1 else 2
    shapes = _shapes(cfg, K, M)
    out = {}
    for name in Params._fields:
        if name not in base:
            continue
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
        out[name] = arr
    return out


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
    agent. (:func:`resolve` does the work; the derived defaults are :data:`DERIVED`.)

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
    leaves = resolve(cfg, given_leaves(cfg, overrides), dtype=dtype)
    params = Params(**{n: leaves[n] for n in Params._fields})
    if not host:  # one transfer of every leaf (a jnp.asarray per leaf costs ~0.1 ms of dispatch each)
        params = Params(*jax.device_put(list(params)))
    if check:
        validate(cfg, params)
    return params


def _out_of_bounds(decl: Decl, flat: np.ndarray) -> np.ndarray:
    """Per element of ``flat`` (rows x elements): outside the declared bounds or choices."""
    if decl.allowed is not None:
        return ~np.isin(flat, np.asarray(decl.allowed, dtype=float))
    el = np.zeros(flat.shape, dtype=bool)
    if decl.lo is not None:
        el |= flat <= decl.lo if decl.lo_open else flat < decl.lo
    if decl.hi is not None:
        el |= flat >= decl.hi if decl.hi_open else flat > decl.hi
    return el


def _bounds_rule(name: str, decl: Decl, get):
    """The declared bounds of one leaf (or plug-in number), as a rule of :func:`check_rows`."""

    def nonfinite(flat):
        return np.isnan(flat).any(axis=1) | ((not decl.allow_inf) & np.isinf(flat).any(axis=1))

    def bad(sel):
        flat = get(sel)
        flat = flat.reshape(flat.shape[0], -1)
        if decl.form in ("matrix", "agent_matrix"):
            return nonfinite(flat)  # matrices: definiteness below, not elementwise bounds
        return nonfinite(flat) | _out_of_bounds(decl, flat).any(axis=1)

    def message(r):
        arr = get(np.array([r]))[0]
        flat = arr.reshape(1, -1)
        if nonfinite(flat)[0]:
            return name, "must be finite (no NaN or inf)"
        for v in flat[0][_out_of_bounds(decl, flat)[0]][:1]:  # the declaration's own check words it
            try:
                decl.check_value(name, float(v))
            except ScenarioError as err:
                if decl.allowed is not None:
                    return name, f"must be {decl.bounds_text()} per agent"
                return name, err.message.rsplit(", got", 1)[0] + f", got {arr.tolist()}"
        return name, f"must be {decl.bounds_text()}"

    return bad, message


def _psd_rules(name: str, get, strict: bool):
    """Symmetric, then positive (semi)definite (``strict``), as two rules."""

    def asym(sel):
        a = get(sel)
        return ~np.all(np.abs(a - np.swapaxes(a, -1, -2)) <= 1e-9 * np.abs(np.swapaxes(a, -1, -2)), axis=(-2, -1))

    def indefinite(sel):
        w = np.linalg.eigvalsh(get(sel))
        return (strict & np.any(w <= 0, axis=-1)) | np.any(w < 0, axis=-1)

    return [(asym, lambda r: (name, "must be symmetric")),
            (indefinite, lambda r: (name, f"must be positive {'definite' if strict else 'semidefinite'}"))]


def _rules(cfg, leaves: dict, batched: frozenset) -> list[tuple[Callable, Callable]]:
    """Every check of one scenario's numbers, in order, each ``(bad, message)``: ``bad(sel)`` the
    rows ``sel`` that break it (a boolean per row), ``message(r)`` the ``(field, text)`` of row r
    (or the error itself, when it is a subclass such as a ``GraphError``)."""

    def get(name):
        x = np.asarray(leaves[name], dtype=np.float64)
        shared = x[None]  # one row, broadcast against the others by every rule
        return (lambda sel: x[sel]) if name in batched else (lambda sel: shared)

    g = {name: get(name) for name in Params._fields}
    rules: list[tuple[Callable, Callable]] = [_bounds_rule(name, DECLS[name], g[name]) for name in Params._fields]

    def row(name, r):
        return g[name](np.array([r]))[0]

    def late(sel):
        on = g["attack_on"](sel) > 0
        return (on & (g["attack_t_end"](sel) <= g["attack_t_start"](sel))).any(axis=1)

    def late_message(r):
        on = row("attack_on", r) > 0
        t0, t1 = row("attack_t_start", r), row("attack_t_end", r)
        i = int(np.nonzero(on & (t1 <= t0))[0][0])
        return f"attack[agent {i + 1}].t_end", f"must be > t_start ({t0[i]:g}), got {t1[i]:g}"

    rules.append((late, late_message))
    rules += _attack_structure_rules(cfg, g, row)
    for slot in kinds.plugin_layout(cfg):  # each plug-in number against its own declaration
        o, size = slot.offset, slot.size
        rules.append(_bounds_rule(slot.decl.key.replace("attack[]", "attack[q]"), slot.decl,
                                  lambda sel, o=o, size=size: g["plugin_numbers"](sel)[:, o:o + size]))
    rules.append((lambda sel: (lambda w: w[:, 1] <= w[:, 0])(g["window"](sel)),
                  lambda r: ("window", "must satisfy t0 < t1")))
    rules.append(_connectivity_rule(cfg, g["edge_weights"]))

    def keyframes_order(sel):
        ft = g["formation_times"](sel)
        return np.any(ft[:, :, 1] < ft[:, :, 0], axis=1) | np.any(ft[:, 1:, 0] < ft[:, :-1, 1], axis=1)

    rules.append((keyframes_order, lambda r: (
        "formation_times", "keyframes need t_reach <= t_leave <= next keyframe's t_reach")))
    rules.append((lambda sel: np.any(np.diff(g["traj_times"](sel), axis=1) <= 0, axis=1),
                  lambda r: ("traj_times", "must be strictly increasing")))

    def sigma_message(r):
        sigmas = row("sigma", r)
        bad = np.nonzero(np.any(np.linalg.eigvals(sigmas).real <= 0, axis=-1))[0]
        i = int(bad[0])
        who = "" if np.all(sigmas == sigmas[i]) else f" (agent {i + 1})"
        return "sigma", f"must have eigenvalues with positive real part{who}"

    rules.append((lambda sel: np.any(np.linalg.eigvals(g["sigma"](sel)).real <= 0, axis=(-2, -1)), sigma_message))
    for name in ("R_gps", "R_rel", "P0"):
        rules += _psd_rules(name, g[name], strict=True)
    rules += _psd_rules("Q", g["Q"], strict=False)
    if cfg.isotropic_filter:
        eye = np.eye(cfg.dim)
        for name in ("Q", "R_gps", "R_rel", "P0"):
            def aniso(sel, get=g[name]):
                m = get(sel)
                ref = m[:, :1, :1] * eye
                return ~np.all(np.abs(m - ref) <= 1e-12 * np.abs(ref), axis=(-2, -1))

            rules.append((aniso, lambda r, name=name: (
                name, "isotropic_filter = true needs a multiple of the identity; "
                "set isotropic_filter = false for a general matrix")))
    return rules


def _connectivity_rule(cfg, get):
    """A masked graph: the present edges (weight > 0) must stay connected (one check per pattern)."""

    def failure(present: tuple):
        try:
            check_components("edge_weights", cfg.n_agents, [e for e, p in zip(cfg.edges, present) if p],
                             "sensing graph of the present edges (weight > 0)")
        except ScenarioError as err:
            return err
        return None

    def bad(sel):
        w = get(sel)
        out = np.zeros(w.shape[0], dtype=bool)
        some = np.nonzero(np.any(w <= 0, axis=1))[0]
        if some.size:
            pats, inv = np.unique(w[some] > 0, axis=0, return_inverse=True)
            fails = np.array([failure(tuple(p)) is not None for p in pats])
            out[some] = fails[np.asarray(inv).reshape(-1)]
        return out

    def message(r):
        err = failure(tuple(get(np.array([r]))[0] > 0))
        assert err is not None
        return err  # a GraphError

    return bad, message


def _attack_structure_rules(cfg, g, row) -> list:
    """The attack numbers that need machinery compiled in (Config flags) find it: never silently
    no attack. (The scenario loader sets the flags from the ``[[attack]]`` tables.)"""
    L = int(getattr(cfg, "replay_buffer", 0))

    def on(sel):
        return g["attack_on"](sel) > 0

    def walk(sel):
        return np.any(on(sel) & (g["attack_walk_intensity"](sel) > 0), axis=1) & (not getattr(cfg, "attack_walk", False))

    def stealth(sel):
        return np.any(on(sel) & (g["attack_stealth_target"](sel) > 0), axis=1) & (
            not getattr(cfg, "attack_stealth", False))

    def replay(sel):
        steps = np.rint(g["attack_delay"](sel) / cfg.dt)
        return np.any(on(sel) & (steps > 0) & (steps > L - 1), axis=1)

    def replay_message(r):
        need = int(np.max(np.where(row("attack_on", r) > 0, np.rint(row("attack_delay", r) / cfg.dt), 0)))
        return "attack_delay", f"a replay of {need} steps needs Config.replay_buffer >= {need + 1}, got {L}"

    def zero_dir(sel):
        d = g["attack_stealth_dir"](sel)
        return np.any(on(sel) & (g["attack_stealth_target"](sel) > 0) & ~np.any(d != 0, axis=-1), axis=1)

    return [
        (walk, lambda r: ("attack_walk_intensity", "a random walk needs Config.attack_walk = true (its noise stream)")),
        (stealth, lambda r: ("attack_stealth_target", "a stealthy drift needs Config.attack_stealth = true")),
        (replay, replay_message),
        (zero_dir, lambda r: ("attack_stealth_dir", "must not be the zero vector")),
    ]


def check_rows(cfg, leaves: dict, batched=frozenset(), rows: Optional[int] = None):
    """Every rule of :func:`validate` on a batch of scenarios at once (vectorized over the rows).

    Args:
        cfg: the shared structure.
        leaves: leaf -> array; those in ``batched`` carry a leading axis of ``rows``.

    Returns:
        ``None``, or ``(row, ScenarioError)``: the first row that breaks a rule and the error
        :func:`validate` raises on it alone (its first broken rule).
    """
    n = 1 if rows is None else rows
    ok = np.ones(n, dtype=bool)
    first_rule = np.full(n, -1)
    rules = _rules(cfg, leaves, frozenset(batched) if rows is not None else frozenset())
    for k, (bad, _) in enumerate(rules):
        sel = np.nonzero(ok)[0]
        if not sel.size:
            break
        b = bad(sel)
        hit = sel[b if b.shape == sel.shape else np.broadcast_to(b, sel.shape)]
        first_rule[hit] = k
        ok[hit] = False
    if ok.all():
        return None
    r = int(np.nonzero(~ok)[0][0])
    out = rules[first_rule[r]][1](r)
    return r, out if isinstance(out, ScenarioError) else ScenarioError(*out)


def validate(cfg, params: Params) -> None:
    """Check one scenario's numbers host-side (skipped for traced values).

    First every leaf against its declaration (shape, finiteness, bounds), then the rules that
    relate several numbers (attack windows, metric window, keyframe times, definiteness), the
    same rules as :func:`check_rows` (which checks a batch at once).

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
        arrs[name] = arr
    failed = check_rows(cfg, arrs)
    if failed is not None:
        raise failed[1]
