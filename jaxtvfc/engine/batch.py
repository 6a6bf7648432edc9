r"""The batch engine: the one place scenarios are batched (STYLE C12, H42).

Public surface:

* :func:`stack_params` / :func:`broadcast_params` build a batched :class:`~jaxtvfc.config.Params`
  (leading batch axis on every leaf); :func:`batch_size`, :func:`take` and :func:`seed_keys` go
  with them.
* :func:`run_batch` runs B scenarios sharing one Config under B noise keys: with trajectories,
  ``jit(vmap(simulate_one))`` with the batch axis first; in summary mode (``record_every=0``) the
  fast kernel below with per-variant keys (same numbers). Memory-bounded chunks; one compiled
  kernel per (Config, chunk size).
* :func:`run_batch_fast` is the fast kernel. The one-scenario step functions
  (:func:`jaxtvfc._simulate.twin_step`, :func:`jaxtvfc._simulate.attacked_step`) stay the single
  source of truth; the engine evaluates them

  - ``"soa"``: *scalarized* (:mod:`jaxtvfc.engine._soa`): every element of every small logical array
    its own ``(B,)`` vector, structural operations resolved at trace time, everything that
    depends on shared numbers alone computed once for the chunk, the scan carry a flat tuple of
    vectors (the layout measured fastest, ``docs/bench.md``);
  - ``"vmap"``: ``jax.vmap`` (batch first inside), for structures so large that unrolling every
    element would explode the compile time (:func:`choose_engine`).

  The attack-free twin depends on the noise draw and the non-attack numbers only: it is computed
  once per group of variants sharing both (:func:`_twin_groups`), scalarized over the groups, and
  its index gathered to the group's variants. Time is a ``lax.scan`` outside, each step's noise
  drawn for the whole chunk at once (:mod:`jaxtvfc.noise`, one of
  :data:`~jaxtvfc.noise.NOISE_MODES`), Params leaves equal across the batch passed shared (or,
  with ``bake_shared``, compiled in as constants, :class:`_Fixed`), summaries carried in the
  scan, chunks that never recompile (:func:`fast_cache_size`).

Tables of the results: :mod:`jaxtvfc.tables`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, Optional, cast

import jax
import jax.numpy as jnp
import jax.random as jr
import jax.tree_util as jtu
import numpy as np
from jax import lax

from jaxtvfc import attacks, metrics
from jaxtvfc.engine import _soa
from jaxtvfc._simulate import (
    SimResult, attacked_step, init_sim, init_system, simulate_one, system_step, twin_step,
)
from jaxtvfc.config import Config, Params
from jaxtvfc.noise import NOISE_MODES, _batch_draw, _batch_sample, draw_noise, drawn_channels, fold_key

__all__ = [
    "ENGINES",
    "ENGINE_ENV",
    "SHARD_MIN_BATCH",
    "SOA_MAX_ELEMENT_OPS",
    "SOA_MIN_WORK",
    "batch_size",
    "broadcast_params",
    "choose_engine",
    "fast_cache_size",
    "run_batch",
    "run_batch_fast",
    "seed_keys",
    "stack_params",
    "step_element_ops",
    "take",
]


def stack_params(ps: Sequence[Params]) -> Params:
    """Stack Params of one Config on a new leading batch axis."""
    return jtu.tree_map(lambda *x: jnp.stack(x), *ps)


def broadcast_params(p: Params, batch: int) -> Params:
    """Repeat one Params ``batch`` times on a leading axis."""
    return jtu.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), p)


def batch_size(params: Params) -> int:
    """Leading-axis length of a batched Params."""
    return int(params.kappa_f.shape[0])


def take(tree, start: int, stop: int):
    """Slice every leaf's leading axis."""
    return jtu.tree_map(lambda x: x[start:stop], tree)


@functools.partial(jax.jit, static_argnames=("cfg", "record_every"))
def _vmapped(cfg: Config, params: Params, keys, record_every: int):
    return jax.vmap(lambda p, k: simulate_one(cfg, p, k, record_every), in_axes=(0, 0))(params, keys)


def seed_keys(seed: int, batch: int):
    """``batch`` independent keys split from ``jr.key(seed)``."""
    return jr.split(jr.key(seed), batch)


def run_batch(
    cfg: Config,
    params: Params,
    keys=None,
    *,
    seed: int = 0,
    record_every: int = 0,
    chunk_size: Optional[int] = None,
) -> SimResult:
    """Run a batch of scenarios (leading axis B on every Params leaf) under B keys.

    Args:
        cfg: shared static structure.
        params: batched Params.
        keys: ``(B,)`` PRNG keys (default: split from ``seed``).
        record_every: trajectory decimation (0 = summaries only, the sweep default).
        chunk_size: run at most this many scenarios per compiled call (memory bound); the last
            partial chunk is padded so that every call reuses one compiled kernel.

    Returns:
        :class:`~jaxtvfc.SimResult` with host (NumPy) arrays, batch axis first.
    """
    B = batch_size(params)
    if keys is None:
        keys = seed_keys(seed, B)
    if record_every == 0:
        # Summary mode: the fast batch-last kernel with each variant's own key (same numbers as
        # ``jit(vmap(simulate_one))``, tested).
        summary = run_batch_fast(cfg, params, keys, noise="independent", chunk_size=chunk_size)
        return SimResult(summary, None)
    chunk = B if chunk_size is None else max(1, min(int(chunk_size), B))
    outs = []
    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p, k = take(params, start, stop), keys[start:stop]
        p, k = _pad_rows((p, k), chunk)
        res = jax.device_get(_vmapped(cfg, p, k, record_every))
        outs.append(jtu.tree_map(lambda x: np.asarray(x)[: stop - start], res))
    return jtu.tree_map(lambda *x: np.concatenate(x), *outs)


# ----------------------------------------------------------------------------------------------
# The fast batched kernel: batch last, batch-level RNG, summaries only, memory-bounded chunks.


def _pad_rows(tree, n: int):
    """Every leaf of ``tree`` (arrays or key arrays, batch first) extended to ``n`` rows by
    repeating its last row: the padding of a chunk, whose rows past the real ones are dropped."""
    def pad(x):
        extra = n - x.shape[0]
        return x if extra <= 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
    return jtu.tree_map(pad, tree)


def _varying_leaves(params: Params) -> tuple:
    """Per Params field, whether the batched leaf differs across the batch (host-side check).

    Leaves equal for every variant are passed to the kernel *unbatched*: they are read once per
    step instead of once per variant, and everything computed from them alone (e.g. the desired
    trajectory :math:`h(t), \\dot h, \\ddot h` when only attack numbers are swept) is computed once
    per step for the whole batch.
    """
    out = []
    for leaf in params:
        a = np.asarray(leaf)
        out.append(bool(a.shape[0] > 1 and not np.all(a == a[:1])))
    return tuple(out)


def _to_soa(params: Params, vary: tuple) -> Params:
    """Batch-first Params -> kernel layout: varying leaves batch-last, shared leaves unbatched."""
    # On the host (NumPy arrays, transferred by the kernel's call): no small compiled program per
    # leaf shape.
    return Params._make([
        np.array(np.moveaxis(np.asarray(x), 0, -1) if v else np.asarray(x)[0], order="C")
        for x, v in zip(params, vary)
    ])


def _noise_batched(cfg: Config, noise: str) -> bool:
    return bool(cfg.noise) and noise != "common"


ENGINES = ("soa", "vmap")
SOA_MAX_ELEMENT_OPS = 12_000
"""Above this many element operations per step, :func:`choose_engine` picks ``vmap``: the
scalarized program's compile time grows linearly with it (``docs/bench.md``)."""


@functools.lru_cache(maxsize=64)
def step_element_ops(cfg: Config) -> int:
    """Element operations of one attacked step of ``cfg`` once unrolled (:func:`_soa.element_count`)."""
    from jaxtvfc.defaults import default_params

    p = default_params(cfg)
    st = init_sim(cfg, p)
    z = jax.eval_shape(lambda: draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p.x0.dtype))
    return _soa.element_count(
        lambda pp, s, zz: attacked_step(cfg, pp, s.system, s.metrics, s.step, zz, 1.0), p, st, z)


SOA_MIN_WORK = 2e7
"""Below this many agent-steps in one call, :func:`choose_engine` picks ``vmap``. The scalarized
kernel compiles in ~6 s at N = 6 against ~4 s for ``vmap`` and runs ~9x faster on one device
(1.54e7 vs 1.75e6 agent-steps/s, ``docs/bench.md``), so it pays off from a few million
agent-steps; the threshold is kept conservative (e.g. 56 variants of a 60 s run at N = 6) so that
short runs, and the test suite, keep the quicker compile."""

ENGINE_ENV = "JAXTVFC_ENGINE"
"""Environment variable forcing the engine of :func:`choose_engine` (``soa`` or ``vmap``)."""


def choose_engine(cfg: Config, work: Optional[float] = None) -> str:
    """The engine for ``cfg``: ``"soa"`` unless the unrolled step would exceed
    :data:`SOA_MAX_ELEMENT_OPS`, or the call's ``work`` (agent-steps) is below
    :data:`SOA_MIN_WORK` (the compile would cost more than it saves). ``$JAXTVFC_ENGINE`` forces
    one.

    Raises:
        ValueError: ``$JAXTVFC_ENGINE`` is not one of :data:`ENGINES`.
    """
    import os

    forced = os.environ.get(ENGINE_ENV)
    if forced:
        if forced not in ENGINES:
            raise ValueError(f"{ENGINE_ENV} must be one of {ENGINES}, got {forced!r}")
        return forced
    if step_element_ops(cfg) > SOA_MAX_ELEMENT_OPS:
        return "vmap"
    if work is not None and work < SOA_MIN_WORK:
        return "vmap"
    return "soa"


def fast_cache_size() -> int:
    """Number of compiled fast kernels (for no-recompile checks)."""
    return sum(f._cache_size() for f in (_soa_chunk, _vmap_chunk))  # pyright: ignore[reportAttributeAccessIssue]


def run_batch_fast(
    cfg: Config,
    params,
    key=None,
    *,
    batch: Optional[int] = None,
    seed: int = 0,
    noise: str = "independent",
    rng_impl: Optional[str] = None,
    chunk_size: Optional[int] = None,
    n_steps: Optional[int] = None,
    vary: Optional[Sequence[str]] = None,
    unroll: int = 1,
    devices: Optional[Sequence] = None,
    engine: Optional[str] = None,
    bake_shared: bool = False,
) -> metrics.Summary:
    r"""Summaries of a batch of scenarios with the fast structure-of-arrays kernel.

    Layout: the batch is the *last* axis of every batched input; each step of the one-scenario
    functions is evaluated by the engine (module docstring: ``"soa"`` scalarized, every element
    a ``(B,)`` vector, or ``"vmap"``); the attack-free twin runs once per group of variants with
    the same non-attack numbers and noise; time is a ``lax.scan`` outside, and only the running
    summaries of :mod:`jaxtvfc.metrics` are carried (no trajectories: memory is O(chunk), not
    O(chunk x steps)).

    Noise (``noise``; the draws of :mod:`jaxtvfc.noise`):

    * ``"independent"`` (default): variant v has its own key, ``key_v = fold_key(key, v)`` for
      its global index v (or ``key[v]`` when ``key`` holds ``(B,)`` keys), and sees exactly the
      noise ``jaxtvfc.simulate(..., key_v)`` sees. A variant's numbers are a pure function of
      (key, v, step): independent of chunk size, its position in a chunk, padding and devices.
    * ``"hash"``: like ``independent`` (same per-variant keys) but drawn by
      :func:`jaxtvfc.noise.hash_normals` (a counter-based integer hash instead of threefry:
      cheaper, not cryptographic, tails cut at ~5.3 sigma; no one-scenario counterpart).
    * ``"common"``: common random numbers: every variant (in every chunk) sees the same noise,
      exactly the draws :func:`jaxtvfc.simulate` makes with ``key``. Variants are then *not*
      independent: their results are positively correlated, so differences between variants
      (e.g. mode A vs mode B, attack 1 vs attack 2) have a much lower variance than with
      independent noise (classic variance reduction), while a Monte Carlo average over the
      batch does not average noise at all (it is one noise realisation). Use it to compare
      variants; use independent noise (or several CRN seeds) to estimate distributions.

    ``rng_impl`` (e.g. ``"rbg"``) picks the key implementation when ``key`` is None.

    Devices: a chunk runs on one device, or sharded over several (``jax.shard_map``, a 1-D mesh
    over the batch axis, the chunk padded to a multiple of the device count): the tables are the
    same bit for bit (tested). On CPU the entry points create one host device per core
    (:mod:`jaxtvfc.resources`).

    Args:
        cfg: shared static structure.
        params: batched Params (leading batch axis), or a callable ``(start, stop) -> Params``
            batched over ``stop - start`` (then ``batch`` is required): chunks are built on
            demand, so host memory holds one chunk of inputs at a time.
        key: master PRNG key, or ``(B,)`` per-variant keys (``independent``/``hash`` only);
            default ``jr.key(seed)``.
        batch: total number of variants (required with a callable ``params``).
        seed: used when ``key`` is None.
        noise: one of :data:`~jaxtvfc.noise.NOISE_MODES` (``"common"``, ``"independent"``,
            ``"hash"``).
        rng_impl: PRNG implementation for the default key (``None`` = JAX default, threefry).
        chunk_size: variants per compiled call (memory bound); the last chunk is padded so one
            compiled kernel serves every chunk. Default: the whole batch.
        n_steps: simulate this many steps instead of ``cfg.n_steps`` (benchmarks).
        vary: names of the Params leaves that differ across variants (default: detected from
            the data; with a callable ``params``, from the first chunk). Other leaves are shared.
        unroll: ``lax.scan`` unroll factor.
        engine: ``"soa"`` (scalarized, :mod:`jaxtvfc.engine._soa`) or ``"vmap"``; default
            :func:`choose_engine` (by the size of the unrolled step and the call's work).
        devices: devices to shard every chunk over (default: all local devices when the chunk
            has at least :data:`SHARD_MIN_BATCH` variants and there are several, else the first
            local device).
        bake_shared: with the ``"soa"`` engine, compile the leaves shared by the whole batch
            into the kernel as constants (:class:`_Fixed`): every branch on them alone (the
            topology's presence mask, mode and detector switches, guards on gains) is resolved
            while tracing and the branch not taken is never computed (measured on the headline
            sweep: +12 % rate, -20 % compile, ``docs/bench.md``). The numbers are the same as
            without (tested); the price is one compile per distinct set of shared values, so it
            is for callers whose shared values are fixed across many calls (the sweep layer,
            one set per structure group). Default off: one compiled kernel for any values.

    Returns:
        :class:`~jaxtvfc.metrics.Summary` of NumPy arrays, batch axis first.

    Raises:
        ValueError: unknown noise mode or engine, missing ``batch``, per-variant keys with ``common`` or of
            the wrong length, or a later chunk varying in a leaf declared shared.
    """
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {NOISE_MODES}, got {noise!r}")
    get: Callable[[int, int], Params]
    if callable(params):
        if batch is None:
            raise ValueError("batch is required when params is a callable")
        B = int(batch)
        get = cast(Callable[[int, int], Params], params)
    else:
        B = batch_size(params)
        get = lambda a, b: take(params, a, b)  # noqa: E731
    if B < 1:
        raise ValueError(f"batch: at least one variant, got {B}")
    steps = cfg.n_steps if n_steps is None else int(n_steps)
    chunk = B if chunk_size is None else max(1, min(int(chunk_size), B))
    if key is None:
        key = jr.key(seed, impl=rng_impl)
    if not jnp.issubdtype(jnp.asarray(key).dtype, jax.dtypes.prng_key):
        raise ValueError("key: give a typed PRNG key (jax.random.key) or an array of them")
    per_key = jnp.ndim(key) == 1
    if per_key and noise == "common":
        raise ValueError("key: noise 'common' takes one key shared by the batch, got an array of keys")
    if per_key and key.shape[0] != B:
        raise ValueError(f"key: {key.shape[0]} per-variant keys for a batch of {B}")
    if jnp.ndim(key) > 1:
        raise ValueError(f"key: one key or a (B,) array of keys, got shape {key.shape}")
    first = get(0, min(chunk, B))
    if vary is None:
        vflags = _varying_leaves(first) if callable(params) else _varying_leaves(params)
    else:
        unknown = set(vary) - set(Params._fields)
        if unknown:
            raise ValueError(f"vary names unknown Params fields: {sorted(unknown)}")
        vflags = tuple(f in vary for f in Params._fields)
    draw = drawn_channels(cfg, first, vflags, noise)
    eng = choose_engine(cfg, work=float(B) * cfg.n_agents * steps) if engine is None else engine
    if eng not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    devs = _shard_devices(devices, chunk)
    # The compiled chunk: a multiple of the device count, at least 2 variants per device (with a
    # batch axis of size 1 XLA drops the axis and one summary rounds differently in the last bit,
    # measured: the padding keeps a variant's numbers the same for every chunk size).
    # Each device's share is padded so that the kernel's vectors do not alias in the cache
    # (:func:`_stride_friendly`).
    width = _stride_friendly(max(2, -(-chunk // len(devs))), 3) * len(devs)

    def kernel(p, k):
        arrays, (groups, gather, tvary, fixed) = _chunk_inputs(cfg, p, vflags, noise,
                                                               bake=bake_shared and eng == "soa")
        if len(devs) > 1:  # shard_map places the shards
            return _sharded_chunk(cfg, tuple(devs), eng, width, groups, gather, vflags, tvary, noise, draw,
                                  steps, int(unroll), fixed)(*arrays, k)
        kw = dict(batch=width, groups=groups, gather=gather, vary=vflags, twin_vary=tvary, noise=noise,
                  draw=draw, n_steps=steps, unroll=int(unroll))
        if eng == "vmap":
            return _vmap_chunk(cfg, *jax.device_put((*arrays, k), devs[0]), **kw)
        return _soa_chunk(cfg, *jax.device_put((*arrays, k), devs[0]), fixed=fixed, **kw)
    pending: list = []
    out: list = []  # [Summary of preallocated (B, ...) host arrays], filled chunk by chunk

    def collect(item):
        # Copied into the preallocated table (no list of chunks, no final concatenation): host
        # memory holds the table once plus the chunks in flight.
        res, lo, hi = item
        res = jax.device_get(res)
        if not out:
            out.append(jtu.tree_map(lambda x: np.empty((B,) + np.shape(x)[:-1], np.asarray(x).dtype), res))
        jtu.tree_map(lambda dst, x: dst.__setitem__(slice(lo, hi), np.moveaxis(np.asarray(x), -1, 0)[: hi - lo]),
                     out[0], res)

    for start in range(0, B, chunk):
        stop = min(start + chunk, B)
        p = first if start == 0 else get(start, stop)
        p = _pad_rows(p, width)
        if start > 0:
            for f, v, leaf in zip(Params._fields, vflags, p):
                a = np.asarray(leaf)
                if not v and not np.all(a == np.asarray(getattr(first, f))[:1]):
                    raise ValueError(
                        f"Params leaf {f!r} was shared in the first chunk but differs later; "
                        "pass vary=[...] naming every swept leaf"
                    )
        if noise == "common":
            k = key
        elif per_key:
            k = _pad_rows(key[start:stop], width)
        else:
            # Padding slots get the keys of the indices past the chunk; their rows are dropped.
            k = _variant_keys(key, jnp.uint32(start), width)
        res = kernel(p, k)
        # Dispatch is asynchronous: at most two chunks are in flight, so host memory stays O(chunk).
        pending.append((res, start, stop))
        if len(pending) > 2:
            collect(pending.pop(0))
    for item in pending:
        collect(item)
    return out[0]



# ----------------------------------------------------------------------------------------------
# The scalarized structure-of-arrays kernel (:mod:`jaxtvfc.engine._soa`), the twin once per group.


def _is_elems(x) -> bool:
    return isinstance(x, np.ndarray) and x.dtype == object


def _flatten_elems(tree):
    """A pytree of element arrays -> (flat list of elements, what rebuilds it)."""
    leaves, treedef = jtu.tree_flatten(tree, is_leaf=_is_elems)
    meta = (treedef, [(leaf.shape, getattr(leaf, "dtype_", None)) for leaf in leaves])
    return [e for leaf in leaves for e in leaf.flat], meta


def _unflatten_elems(flat, meta):
    treedef, shapes = meta
    leaves, i = [], 0
    for shape, dt in shapes:
        n = int(np.prod(shape, dtype=int))
        arr = _soa._objarray(shape, dt)
        for j, idx in enumerate(np.ndindex(shape)):
            arr[idx] = flat[i + j]
        leaves.append(arr)
        i += n
    return jtu.tree_unflatten(treedef, leaves)


def _carry_cast(flat, dtypes, batch: Optional[int]):
    """Carry elements with their logical dtypes; ``batch`` given: every element a ``(batch,)``."""
    out = []
    for e, dt in zip(flat, dtypes):
        x = jnp.asarray(e, dt)
        if batch is not None and x.ndim == 0:
            x = lax.broadcast_in_dim(x, (batch,), ())
        out.append(x)
    return out


def _leaf_dtypes(shapes_tree) -> list:
    return [leaf.dtype for leaf in jtu.tree_leaves(shapes_tree) for _ in range(int(np.prod(leaf.shape, dtype=int)))]


def _elements_of(tree, flags):
    return jtu.tree_map(lambda x, b: _soa.to_elements(x, b), tree, flags)


def _lanes(a: Any, t: Any, batch: int, width: int, dtype, pad: int = 0) -> np.ndarray:
    """Element arrays of the attacked lanes (``batch``) and the twin's (``width``) side by side:
    an element equal on both sides (the same value, or the same constant) stays one shared
    element, otherwise it is the ``(batch + width + pad,)`` vector ``[attacked, twin, pad]``, the
    ``pad`` lanes copies of the last twin lane (:func:`_stride_friendly`; never read)."""
    ctx_a, ctx_t = _soa._Ctx(batch), _soa._Ctx(width)
    out = _soa._objarray(a.shape, dtype)
    for idx in np.ndindex(a.shape):
        ea, et = a[idx], t[idx]
        same = ea is et or (_soa._is_const(ea) and _soa._is_const(et) and np.asarray(ea) == np.asarray(et)
                            and np.asarray(ea).dtype == np.asarray(et).dtype)
        if same:
            out[idx] = ea
        else:
            tw = ctx_t.full(et, dtype)
            out[idx] = jnp.concatenate([ctx_a.full(ea, dtype), tw] + ([jnp.repeat(tw[-1:], pad)] if pad else []))
    return out


def _stride_friendly(n: int, twos: int) -> int:
    """The smallest ``m >= n`` that is a multiple of 8 with at most ``twos`` factors of 2
    (``n`` itself below 64): the lane count of the scalarized kernel's vectors.

    The scalarized step keeps every element as its own ``(m,)`` vector. Measured on this
    machine's 2-core EPYC (float64, 200 steps, 2 devices; agent-steps/s):

    * ``m`` a multiple of a large power of two: the vectors all start at one offset modulo the
      4 KiB period of the L1 cache's sets, and a fused loop over twenty of them (8 ways per set)
      evicts its own lines: 1.89e7 against 3.33e7 (common noise, no twin, 8,192 against 8,256
      lanes per device), 5.28e6 against 9.06e6 (independent noise, its twin per variant: 16,384
      against 16,400 lanes per device);
    * ``m`` not a multiple of 8 (whole 64-byte lines of float64): 3.9e6 against 3.2e7 (common
      noise with the twin lanes, 8,199 against 8,200 variants per device).

    A few padding lanes (under 0.2 % of a large chunk) avoid both.
    """
    if n < 64:
        return n
    m = -(-n // 8) * 8
    while m % (2 ** (twos + 1)) == 0:
        m += 8
    return m


def _take_lanes(e: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """Lanes ``lo:hi`` of every batched element (shared elements as they are)."""
    out = _soa._objarray(e.shape, getattr(e, "dtype_", None))
    for idx in np.ndindex(e.shape):
        out[idx] = e[idx][lo:hi] if _soa._batched(e[idx]) else e[idx]
    return out


@functools.partial(
    jax.jit,
    static_argnames=("cfg", "batch", "groups", "gather", "vary", "twin_vary", "noise", "draw", "n_steps",
                     "unroll", "fixed"),
)
def _soa_chunk(cfg: Config, params: Params, twin_params: Params, gidx, key, *, batch: int,
               groups: int, gather: bool, vary: tuple, twin_vary: tuple, noise: str, draw: tuple,
               n_steps: int, unroll: int, fixed: Optional["_Fixed"] = None):
    """One chunk of the scalarized kernel: the ``Summary`` with a trailing batch axis.

    ``params``: varying leaves ``(..., batch)``, shared leaves unbatched. ``twin_params``: the
    twin's numbers, varying leaves ``(..., groups)`` (none when the chunk shares one twin); with
    ``gather`` (common noise), ``gidx`` ``(batch,)`` maps each variant to its twin group
    (``groups >= 2``, the last group repeated if need be, :func:`_chunk_inputs`); otherwise the
    twin is per variant (``groups == batch``). ``fixed``: the shared leaves as constants
    (:class:`_Fixed`), or None (traced).

    The twin runs as ``groups`` extra *lanes* of the attacked system's vectors: one scalarized
    program (:func:`jaxtvfc._simulate.system_step`) advances ``batch + groups`` closed loops, the
    last ``groups`` with every attack field neutral (:func:`jaxtvfc.attacks.attack_free`), so
    the twin costs ``groups / batch`` of a step and nothing to compile. An element equal in both
    parts stays shared (:func:`_lanes`); the metrics then read the first ``batch`` lanes and the
    twin's index gathered from the others. Every lane is a vector element whatever the group
    count, so a sweep's numbers do not depend on how its chunks group (tested).
    """
    dtype = params.x0.dtype
    if fixed is not None:
        params, twin_params = fixed.apply(params, twin_params)
    pe = _elements_of(params, Params(*vary))
    twin_on = bool(cfg.reference_twin)
    G = groups if twin_on else 0
    P = _stride_friendly(batch + G, 4) - batch - G if twin_on else 0
    W = batch + G + P
    if twin_on:
        # The twin's numbers: the attack fields neutral constants, every leaf shared by both
        # parts the attacked system's own element (one shared value, not two).
        te = _elements_of(twin_params, Params(*twin_vary))
        shapes = jtu.tree_map(lambda x, v: jnp.zeros(x.shape[:-1] if v else x.shape, x.dtype),
                              twin_params, Params(*twin_vary))
        with jax.ensure_compile_time_eval():
            free = attacks.attack_free(shapes)
        te = Params._make([
            _soa._split_const(np.asarray(getattr(free, f))) if f in attacks.ATTACK_FIELDS
            else (pa if not (v or tv) else ta)
            for f, pa, ta, v, tv in zip(Params._fields, pe, te, vary, twin_vary)
        ])
        le = Params._make([_lanes(a, t, batch, G, x.dtype, P) for a, t, x in zip(pe, te, params)])
    else:
        le = pe
    one = jax.eval_shape(lambda p: init_sim(cfg, p), jtu.tree_map(
        lambda x, v: jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype), params, Params(*vary)))
    sys_flat, sys_meta = _flatten_elems(_soa.scalarize(lambda p: init_system(cfg, p), W)(le))
    met_flat, met_meta = _flatten_elems(_soa.scalarize(lambda p: metrics.init_metrics(cfg, p), batch)(pe))
    sys_dt, met_dt = _leaf_dtypes(one.system), _leaf_dtypes(one.metrics)
    k0 = jnp.zeros((), jnp.int32)
    carry0 = (_carry_cast(sys_flat, sys_dt, W), _carry_cast(met_flat, met_dt, batch), k0,
              _batch_draw(cfg, key, k0, noise, draw))

    step = _soa.scalarize(lambda p, s, kk, zz: system_step(cfg, p, s, kk, zz), W)
    met_step = _soa.scalarize(
        lambda p, m, kk, i, r, a, act, dv, pos, des: metrics.metrics_step(cfg, p, m, kk, i, r, a, act, dv,
                                                                           pos - des), batch)

    def body(carry, _):
        sys_c, met_c, k, raw = carry
        z, zb = _batch_sample(cfg, raw, batch, dtype, noise)
        if zb and G:  # per-variant noise: the twin lanes are the variants' own twins (G == batch)
            z = jtu.tree_map(lambda x: jnp.concatenate([x, x] + ([x[..., -P:]] if P else []), axis=-1), z)
        ze = jtu.tree_map(lambda x: _soa.to_elements(x, zb), z)
        ke = _soa.to_elements(k, False)
        sys_new, out, alarm = step(le, _unflatten_elems(sys_c, sys_meta), ke, ze)
        if G:
            idx = out.index[()]
            if not _soa._batched(idx):  # (not reached: the twin lanes differ from the others)
                ref = idx
            elif gather:
                ref = jnp.take(idx[batch:batch + G], gidx)  # (groups,) -> (batch,)
            else:
                ref = idx[batch:batch + G]  # the twin per variant
            ref_e = _soa._objarray(())
            ref_e[()] = ref
        else:
            ref_e = _soa.to_elements(jnp.ones((), dtype), False)
        att = [_take_lanes(x, 0, batch)
               for x in (out.index, alarm, out.attack_active, out.diverged, out.position, out.desired)]
        met_new = met_step(pe, _unflatten_elems(met_c, met_meta), ke, att[0], ref_e, *att[1:])
        sys_c = _carry_cast(_flatten_elems(sys_new)[0], sys_dt, W)
        met_c = _carry_cast(_flatten_elems(met_new)[0], met_dt, batch)
        return (sys_c, met_c, k + 1, _batch_draw(cfg, key, k + 1, noise, draw)), None

    (_, met_c, _, _), _ = lax.scan(body, carry0, None, length=n_steps, unroll=unroll)
    summ = _soa.scalarize(lambda p, m: metrics.finalize(cfg, p, m, n_steps), batch)(
        pe, _unflatten_elems(met_c, met_meta))
    return jtu.tree_map(lambda e: _soa.from_elements(e, batch), summ, is_leaf=_is_elems)


@functools.partial(
    jax.jit,
    static_argnames=("cfg", "batch", "groups", "gather", "vary", "twin_vary", "noise", "draw", "n_steps",
                     "unroll", "layout"),
)
def _vmap_chunk(cfg: Config, params: Params, twin_params: Params, gidx, key, *, batch: int, groups: int,
                gather: bool, vary: tuple, twin_vary: tuple, noise: str, draw: tuple, n_steps: int,
                unroll: int, layout: str = "first"):
    """The same chunk as :func:`_soa_chunk` with ``jax.vmap``: for large structures, where
    unrolling every element would explode the compile time. ``layout``: the carried state's batch
    axis first (``"first"``, the engine) or last (``"last"``, ``in_axes=out_axes=-1``; compared in
    ``docs/bench.md``)."""
    ax = 0 if layout == "first" else -1
    dtype = params.x0.dtype
    pax = Params(*[-1 if v else None for v in vary])  # pyright: ignore[reportArgumentType]
    tax = Params(*[-1 if v else None for v in twin_vary])  # pyright: ignore[reportArgumentType]
    twin_on = bool(cfg.reference_twin)
    nb = _noise_batched(cfg, noise)
    # The twin is vmapped over its groups (at least 2 under common noise, :func:`_chunk_inputs`)
    # or per variant, and its index gathered to the variants.
    n_twin = batch if nb else groups
    state = jax.vmap(lambda p: init_sim(cfg, p)._replace(twin=None, step=None), in_axes=(pax,),
                     out_axes=ax)(params)
    if twin_on:
        twin = jax.vmap(lambda p: init_system(cfg, attacks.attack_free(p)), in_axes=(tax,), out_axes=ax,
                        axis_size=n_twin)(twin_params)
    else:
        twin = None

    def body(carry, _):
        st, tw, k, raw = carry
        z, zb = _batch_sample(cfg, raw, batch, dtype, noise)
        zax = -1 if zb else None
        if twin_on:
            tw, ref = jax.vmap(lambda p, s, zz: twin_step(cfg, p, s, k, zz), in_axes=(tax, ax, zax),
                               out_axes=(ax, 0), axis_size=n_twin)(twin_params, tw, z)
            if gather:
                ref = jnp.take(ref, gidx)
        else:
            ref = jnp.ones((), dtype)
        rax = 0 if jnp.ndim(ref) == 1 else None
        sys_, m = jax.vmap(
            lambda p, s, mm, zz, r: attacked_step(cfg, p, s, mm, k, zz, r)[:2],
            in_axes=(pax, ax, ax, zax, rax), out_axes=ax,
        )(params, st.system, st.metrics, z, ref)
        return (st._replace(system=sys_, metrics=m), tw, k + 1, _batch_draw(cfg, key, k + 1, noise, draw)), None

    k0 = jnp.zeros((), jnp.int32)
    carry0 = (state, twin, k0, _batch_draw(cfg, key, k0, noise, draw))
    (final, _, _, _), _ = lax.scan(body, carry0, None, length=n_steps, unroll=unroll)
    summ = jax.vmap(lambda p, m: metrics.finalize(cfg, p, m, n_steps), in_axes=(pax, ax))(params, final.metrics)
    return jtu.tree_map(lambda x: jnp.moveaxis(x, 0, -1), summ)


class _Fixed:
    """The shared Params leaves of a chunk (attacked system and twin) as compile-time constants,
    hashable by value: a static argument of :func:`_soa_chunk`, which substitutes them for the
    traced leaves, so that :mod:`jaxtvfc.engine._soa` sees NumPy constants and resolves every operation
    on them alone while tracing (a select on a constant predicate is a choice, not a batched
    select of both branches)."""

    def __init__(self, params: Params, vary: tuple, twin_params: Params, twin_vary: tuple):
        self.own = tuple((f, np.asarray(x)) for f, x, v in zip(Params._fields, params, vary) if not v)
        # The twin's attack fields are replaced by neutral constants (:func:`attacks.attack_free`):
        # their values are irrelevant, left traced so that they do not make chunks differ.
        self.twin = tuple((f, np.asarray(x)) for f, x, v in zip(Params._fields, twin_params, twin_vary)
                          if not v and f not in attacks.ATTACK_FIELDS)
        self._key = tuple((f, a.dtype.str, a.shape, a.tobytes()) for f, a in self.own + self.twin)
        self._hash = hash(self._key)

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, _Fixed) and self._key == other._key

    def apply(self, params: Params, twin_params: Params):
        return params._replace(**dict(self.own)), twin_params._replace(**dict(self.twin))


def _twin_groups(params: Params, vflags: tuple, noise_batched: bool):
    """Group the variants of a chunk by their twin's numbers (host side).

    The twin depends on the noise draw and the non-attack numbers only. Returns
    ``(groups, representative indices, gidx)``: one group when nothing the twin reads varies,
    the identity when the noise is per variant.
    """
    B = batch_size(params)
    if noise_batched:
        return B, np.arange(B), np.arange(B)
    cols = [np.asarray(leaf).reshape(B, -1) for name, v, leaf in zip(Params._fields, vflags, params)
            if v and name not in attacks.ATTACK_FIELDS]
    if not cols:
        return 1, np.zeros(1, int), np.zeros(B, int)
    rows = np.concatenate(cols, axis=1)
    _, rep, inv = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    return int(rep.size), rep, inv.reshape(-1)


def _chunk_inputs(cfg: Config, p: Params, vflags: tuple, noise: str, bake: bool = False):
    """Host side of one chunk: kernel-layout arrays ``(params, twin_params, gidx)`` and the static
    layout ``(groups, gather, twin_vary, fixed)``: the twin's (:func:`_twin_groups`), and with
    ``bake`` the shared leaves as constants (:class:`_Fixed`, else None)."""
    B = batch_size(p)
    nb = _noise_batched(cfg, noise)
    groups, rep, gidx = _twin_groups(p, vflags, nb)
    non_attack = tuple(v and f not in attacks.ATTACK_FIELDS for f, v in zip(Params._fields, vflags))
    if nb:  # the twin reads each variant's noise: one per variant
        tvary, tp, gather = non_attack, p, False
    else:
        # One twin per group, at least 2 (the last repeated) and always gathered by ``gidx``: the
        # twin's index reaches the variants by one code path for every group count (also for a
        # chunk that holds one group, or when no non-attack number varies: one twin shared by
        # the chunk). A single twin lane read as a shared scalar was measured 6x slower: XLA
        # fuses the lane's whole computation into every consumer of the scalar.
        rep = np.concatenate([rep, np.repeat(rep[-1:], max(0, 2 - groups))])
        groups, gather = int(rep.size), True
        tvary = non_attack if any(non_attack) else (False,) * len(vflags)
        tp = jtu.tree_map(lambda x: np.asarray(x)[rep], p) if any(non_attack) else \
            jtu.tree_map(lambda x: np.asarray(x)[:1], p)
    arrays = (_to_soa(p, vflags), _to_soa(tp, tvary), np.asarray(gidx, np.int32))
    fixed = _Fixed(arrays[0], vflags, arrays[1], tvary) if bake else None
    return arrays, (groups if not nb else B, gather, tvary, fixed)


def _soa_call(cfg: Config, p: Params, key, vflags: tuple, noise: str, draw: tuple, n_steps: int,
              unroll: int = 1, engine: str = "soa", layout: str = "first", bake_shared: bool = False):
    """Run one chunk of batch-first Params (and its key, or ``(B,)`` keys) on the default device
    (asynchronously): the Summary with a trailing batch axis. The scalarized engine runs it
    padded to :func:`_stride_friendly` variants, as :func:`run_batch_fast` does."""
    n = batch_size(p)
    m = _stride_friendly(n, 3) if engine == "soa" else n
    p = _pad_rows(p, m)
    if jnp.ndim(key) == 1:
        key = _pad_rows(key, m)
    (pp, tp, gidx), (groups, gather, tvary, fixed) = _chunk_inputs(cfg, p, vflags, noise,
                                                                   bake=bake_shared and engine == "soa")
    kw = dict(batch=m, groups=groups, gather=gather, vary=vflags, twin_vary=tvary, noise=noise,
              draw=draw, n_steps=n_steps, unroll=unroll)
    if engine == "vmap":
        return _vmap_chunk(cfg, pp, tp, gidx, key, layout=layout, **kw)
    out = _soa_chunk(cfg, pp, tp, gidx, key, fixed=fixed, **kw)
    return out if m == n else jtu.tree_map(lambda x: x[..., :n], out)


SHARD_MIN_BATCH = 128
"""Smallest chunk that the default dispatch of :func:`run_batch_fast` shards over several local
devices: below it the split (a second compiled program, a cross-device gather of the summaries)
costs more than the second core gains (measured: ``docs/bench.md``, "Devices")."""


def _batch_spec(ndim: int):
    """PartitionSpec splitting a kernel array's *last* axis (the batch) over the mesh axis."""
    return jax.sharding.PartitionSpec(*([None] * (ndim - 1)), "batch")


_SHARDED: dict = {}  # static signature -> jitted sharded kernel


def _sharded_chunk(cfg: Config, devices: tuple, engine: str, batch: int, groups: int, gather: bool,
                   vary: tuple, twin_vary: tuple, noise: str, draw: tuple, n_steps: int, unroll: int,
                   fixed: Optional["_Fixed"] = None):
    """The chunk kernel under ``jax.shard_map`` on a 1-D mesh over ``devices`` (batch axis).

    Every batched kernel array (varying Params leaves, the per-variant keys, ``gidx``, the
    summaries; the twin's Params too when the twin is per variant) carries the batch as its last
    axis, split in ``len(devices)`` equal shards; shared leaves, a ``common`` key and the twin
    groups' Params are replicated (each device computes the few group twins itself). Each device
    runs the one-device kernel on its shard: the same program with ``batch / len(devices)``, so
    every variant's numbers are the same as unsharded (tested). Built once per static signature.
    """
    sig = (cfg, devices, engine, batch, groups, gather, vary, twin_vary, noise, draw, n_steps, unroll, fixed)
    if sig in _SHARDED:
        return _SHARDED[sig]
    mesh = jax.sharding.Mesh(np.asarray(devices, dtype=object), ("batch",))
    P = jax.sharding.PartitionSpec
    n = len(devices)
    per = batch // n
    twin_per_variant = groups == batch and not gather and _noise_batched(cfg, noise)
    fn = _vmap_chunk if engine == "vmap" else functools.partial(_soa_chunk, fixed=fixed)
    kernel = functools.partial(fn, cfg, batch=per, groups=per if twin_per_variant else groups, gather=gather,
                               vary=vary, twin_vary=twin_vary, noise=noise, draw=draw, n_steps=n_steps,
                               unroll=unroll)
    keys_batched = noise != "common"

    def run(params, twin_params, gidx, key):
        pspec = params._make([_batch_spec(jnp.ndim(x)) if v else P() for x, v in zip(params, vary)])
        tspec = twin_params._make([_batch_spec(jnp.ndim(x)) if v and twin_per_variant else P()
                                   for x, v in zip(twin_params, twin_vary)])
        in_specs = (pspec, tspec, P("batch"), P("batch") if keys_batched else P())

        def shard_shape(x, split):
            return jax.ShapeDtypeStruct(x.shape[:-1] + (x.shape[-1] // n,) if split else x.shape, x.dtype)

        # The summary's shapes from one scenario (cheap), not by tracing the whole kernel again.
        one = params._make([jax.ShapeDtypeStruct(x.shape[:-1] if v else x.shape, x.dtype)
                            for x, v in zip(params, vary)])
        shapes = jax.eval_shape(lambda p: metrics.finalize(cfg, p, metrics.init_metrics(cfg, p), n_steps), one)
        out_specs = jtu.tree_map(lambda s: _batch_spec(len(s.shape) + 1), shapes)
        # check_vma=False: the scalarized step mixes shard-varying and replicated operands
        # without the ``pvary`` casts the check wants; every output is per-shard by construction
        # (the batch is the only sharded axis, nothing is reduced over it).
        return jax.shard_map(kernel, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)(params, twin_params, gidx, key)

    _SHARDED[sig] = jax.jit(run)
    return _SHARDED[sig]


@functools.partial(jax.jit, static_argnames=("n",))
def _variant_keys(key, start, n: int):
    """:func:`jaxtvfc.noise.fold_key` of the global variant indices ``v = start, ..., start + n - 1``."""
    return fold_key(key, start + jnp.arange(n, dtype=jnp.uint32))


def _shard_devices(devices: Optional[Sequence], chunk: int) -> list:
    """The devices a chunk of ``chunk`` variants runs on: ``devices`` as given, or by default
    every local device when the chunk has at least :data:`SHARD_MIN_BATCH` variants (else the
    first one)."""
    if devices is not None:
        devs = list(devices)
        if not devs:
            raise ValueError("devices: give at least one device (or None for the default)")
        return devs
    local = jax.local_devices()
    return list(local) if len(local) > 1 and chunk >= SHARD_MIN_BATCH else list(local[:1])
