r"""Measurement noise: the channel table, the standard-normal generators, and a step's draws.

The sensors read five noisy channels (:mod:`jaxtvfc.sensors` scales them by the ``noise_*``
standard deviations of :class:`~jaxtvfc.config.Params`):

=========  ==================  ===========  =====================================================
channel    Params std          shape        what it drives
=========  ==================  ===========  =====================================================
``gps``    ``noise_gps``       ``(N, n)``   GPS reading
``vel``    ``noise_vel``       ``(N, n)``   own-velocity reading
``rel``    ``noise_rel``       ``(N, n)``   neighbour sum of the relative displacements
``relvel`` ``noise_relvel``    ``(N, n)``   weighted neighbour sum of the relative velocities
``relres`` ``noise_rel``       ``(N, n)``   weighted displacement sum, the part not in ``rel``
=========  ==================  ===========  =====================================================

The relative readings enter the closed loop only through neighbour sums with weights fixed in
time (the presence mask in cooperative localization, ``eq:CL``; the edge weights in the control
law, ``eq:control:input``), so their noise is drawn as those sums, exact in distribution
(:func:`jaxtvfc.sensors.relative_noise`): ``3 N n`` normals per step instead of ``2 N D n``,
and ``relres`` is skipped by the batch engine when every agent's present weights are equal
(:func:`drawn_channels`). One step consumes :func:`noise_size` standard normals, laid out flat in
that order (this module owns the one table, :data:`_CHANNELS`).

Attack channels (:data:`_ATTACK_CHANNELS`) are the attacks' own streams, not measurement noise:

=========  ==========================  ===========  ===================
channel    Params scale                shape        drawn when
=========  ==========================  ===========  ===================
``walk``   ``attack_walk_intensity``   ``(N, n)``   ``Config.attack_walk``
=========  ==========================  ===========  ===================

Each is drawn from its own key, ``jr.fold_in(key, stream)`` with a fixed stream tag, then folded
with k like the measurement noise, and only when its Config flag is set: adding a channel leaves
every existing scenario's draws bit for bit as they were (the flat layout above is untouched). It
is drawn even with ``Config.noise = false`` (it is the attack, not noise). Without the flag
``NoiseSample.walk`` is ``None``. Noise at step k is a pure function of ``(key, k)``
(STYLE C11): :func:`draw_noise` is ``standard_normal(jr.fold_in(key, k))``.

Streams. The batch engine (:mod:`jaxtvfc.engine`) draws a whole chunk's noise at once with
:func:`_batch_noise`, in one of :data:`NOISE_MODES`. In the batched modes each variant has its
own key (``draw_key(master, v)`` for the batch's row v, :func:`draw_key`, built by the engine, or given) and
draws exactly what :func:`draw_noise` draws with it (threefry keys, the default; rbg keys are
drawn under ``vmap``, whose bits differ from one key's), so a variant's numbers are a pure
function of (master key, v, k): independent of chunk size, position in the chunk, padding,
device count and sharding. A channel whose std is zero in every variant is not drawn when it
lies past the last drawn channel: the generator is a prefix of the full draw (partitionable
threefry, the JAX default, counts each output word from its own index; tested), so the numbers
of the drawn channels do not change.

Generators. ``independent`` draws threefry keys with :func:`threefry_normals`: JAX's own
threefry hash, uniform map and erf-inverse written out, the bits of ``jax.random.normal``
(tested), 3x faster on CPU, where JAX runs the hash as a rolled loop. :func:`hash_normals` is the
cheaper, non-default counter hash of the ``hash`` mode (per variant key too; not threefry's
numbers). The engine draws step k + 1 while it runs step k and carries the draws in its scan
(:func:`_batch_draw`, :func:`_batch_sample`): drawn inside the step, XLA fuses the elementwise
generator into every consumer of its numbers, which then recompute it.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax import lax

from jaxtvfc._types import AgentVector, Array, Float
from jaxtvfc.config import Config, Params
from jaxtvfc.graph import neighbour_table

__all__ = [
    "NOISE_MODES",
    "NoiseSample",
    "draw_noise",
    "drawn_channels",
    "draw_key",
    "hash_normals",
    "noise_from_flat",
    "noise_size",
    "standard_normal",
    "threefry_normals",
    "zero_noise",
]

NOISE_MODES = ("common", "independent", "hash")
"""The noise modes, one vocabulary for sweep specs (``[sweep] noise``), the sweep and sensitivity
pipelines and the batch engine (``noise=``): ``common`` (common random numbers: one key shared by
the batch, every variant sees the draws of :func:`draw_noise` with it), ``independent`` (threefry,
one key per variant) and ``hash`` (the counter hash, one key per variant)."""


def draw_key(key, draw, variant=0):
    r"""The one Monte Carlo key rule: the noise key of draw ``draw`` of variant ``variant``.

    :math:`k_{d,v} = \mathrm{threefry2x32}(\mathrm{key}(s), (v, d))`: the threefry hash of the
    master key at the 64-bit stream counter whose high word is the variant and whose low word is
    the draw. For variant 0 this is exactly ``jr.fold_in(key, d)`` and ``jr.split(key, K)[d]``
    (partitionable threefry, the JAX default, hashes the counter ``(0, d)`` in both; tested), so
    every Monte Carlo of one scenario over K draws sees the same K streams:
    :func:`jaxtvfc.engine.run_batch` with ``seed = s`` (:func:`jaxtvfc.engine.seed_keys`), the
    engine's row r under a master key (``draw_key(key, r)``), ``jaxtvfc paper --seeds K``,
    ``jaxtvfc sensitivity --seeds K``, ``jaxtvfc triangle --seeds K`` and a sweep with
    ``seeds = K`` (draw d of its variant 0, under either noise mode). A sweep's variant v under
    ``independent`` noise draws :math:`k_{d,v}` (one key per row, a pure function of (s, d, v):
    independent of chunking, devices and the sweep's size); under ``common`` noise every variant
    of draw d shares :math:`k_{d,0}`.

    Args:
        key: a typed threefry PRNG key (``jr.key(seed)``).
        draw: non-negative integer (array) d < 2**32.
        variant: non-negative integer (array) v < 2**32, broadcast with ``draw``.

    Returns:
        one key for scalar indices, else an array of keys of their broadcast shape.
    """
    import jax.extend.random as jexr

    d, v = jnp.broadcast_arrays(jnp.asarray(draw, jnp.uint32), jnp.asarray(variant, jnp.uint32))
    data = jr.key_data(key)
    impl = jr.key_impl(key)

    def one(vi, di):
        return jexr.threefry_2x32(data, jnp.stack([vi, di]))

    if d.ndim == 0:
        return jr.wrap_key_data(one(v, d), impl=impl)
    out = jax.vmap(one)(v.reshape(-1), d.reshape(-1))
    return jr.wrap_key_data(out.reshape(d.shape + (2,)), impl=impl)


class NoiseSample(NamedTuple):
    """Standard-normal draws of one step (scaled by the ``noise_*`` stds when sensing)."""

    gps: AgentVector
    vel: AgentVector
    rel: AgentVector
    relvel: AgentVector
    relres: AgentVector
    walk: Optional[AgentVector] = None


# The channel table: (NoiseSample field, Params standard deviation); every channel is (N, n).
_CHANNELS = (
    ("gps", "noise_gps"),
    ("vel", "noise_vel"),
    ("rel", "noise_rel"),
    ("relvel", "noise_relvel"),
    ("relres", "noise_rel"),
)
# The attack channels: (NoiseSample field, Params scale, Config flag, stream tag of its own key).
_ATTACK_CHANNELS = (("walk", "attack_walk_intensity", "attack_walk", 0x57414C4B),)
assert tuple(c[0] for c in _CHANNELS + _ATTACK_CHANNELS) == NoiseSample._fields
_NOISE_STDS = tuple(c[1] for c in _CHANNELS)


def _attack_noise(cfg: Config, key, k, dtype, noise: Optional[str] = None) -> dict:
    """Step k's draws of the attack channels whose Config flag is set (``{field: array}``).

    ``noise`` given: the batch engine's layout (trailing batch axis; ``key`` holds one key per
    variant unless ``common``) for the modes of :func:`_batch_noise`; otherwise one scenario's draw,
    as :func:`draw_noise` makes it.
    """
    out = {}
    N, n = cfg.n_agents, cfg.dim
    for field, _, flag, tag in _ATTACK_CHANNELS:
        if not getattr(cfg, flag):
            continue
        if noise is None or noise == "common":
            out[field] = standard_normal(jr.fold_in(jr.fold_in(key, tag), k), (N, n), dtype)
        elif noise == "hash":
            out[field] = jax.vmap(
                lambda kv: hash_normals(jr.fold_in(kv, tag), k, (N, n), dtype), out_axes=-1
            )(key)
        else:
            out[field] = jax.vmap(
                lambda kv: standard_normal(jr.fold_in(jr.fold_in(kv, tag), k), (N, n), dtype), out_axes=-1
            )(key)
    return out


def _channel_shapes(cfg: Config) -> tuple:
    """Shape of each channel of one step, in the flat layout's order."""
    return tuple((cfg.n_agents, cfg.dim) for _ in _CHANNELS)


def _channel_sizes(cfg: Config) -> tuple:
    """Number of normals per channel, in the flat layout's order."""
    return tuple(math.prod(s) for s in _channel_shapes(cfg))


def noise_size(cfg: Config) -> int:
    """Number of standard normals one step of one scenario consumes."""
    return sum(_channel_sizes(cfg))


def _split_noise(cfg: Config, flat) -> NoiseSample:
    """Split ``(noise_size, *tail)`` normals into a :class:`NoiseSample` (trailing axes kept last)."""
    tail = tuple(flat.shape[1:])
    parts, start = [], 0
    for shape, size in zip(_channel_shapes(cfg), _channel_sizes(cfg)):
        parts.append(flat[start : start + size].reshape(shape + tail))
        start += size
    return NoiseSample(*parts)


def noise_from_flat(cfg: Config, flat: Float[Array, " size"]) -> NoiseSample:
    """Split a flat vector of :func:`noise_size` normals into a :class:`NoiseSample`."""
    return _split_noise(cfg, flat)


def zero_noise(cfg: Config, dtype) -> NoiseSample:
    """An all-zero sample (noise-free runs), the attack channels ``cfg`` draws included (as zeros)."""
    zeros = {field: jnp.zeros((cfg.n_agents, cfg.dim), dtype)
             for field, _, flag, _ in _ATTACK_CHANNELS if getattr(cfg, flag)}
    return noise_from_flat(cfg, jnp.zeros((noise_size(cfg),), dtype))._replace(**zeros)


def standard_normal(key, shape, dtype):
    """Standard normals drawn in float32 and cast to ``dtype``.

    Seven digits are ample for measurement noise; drawing in float32 halves the random bits (the
    generator dominates the batched step) and gives float32 and float64 runs identical noise.
    """
    return jr.normal(key, shape, jnp.float32).astype(dtype)


def draw_noise(cfg: Config, key, k, dtype) -> NoiseSample:
    """Step k's noise for one scenario: ``standard_normal(jr.fold_in(key, k))`` (zeros if off)."""
    extra = _attack_noise(cfg, key, k, dtype)
    if not cfg.noise:
        return zero_noise(cfg, dtype)._replace(**extra)
    return noise_from_flat(cfg, standard_normal(jr.fold_in(key, k), (noise_size(cfg),), dtype))._replace(**extra)


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))


def _threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32, 20 rounds (Salmon et al., SC'11): JAX's counter hash, written out.

    The very function of ``jax.random``'s ``threefry2x32`` primitive (the same rotations, key
    schedule and round count, so the same bits; tested), unrolled: JAX lowers it on CPU as a
    5-trip rolled loop, each trip a pass over memory; unrolled, XLA fuses the whole hash and what
    consumes it into one loop. Arguments are ``uint32`` arrays of broadcastable shapes.
    """
    ks = (k0, k1, k0 ^ k1 ^ np.uint32(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x0 = x0 + x1
            x1 = x0 ^ ((x1 << np.uint32(r)) | (x1 >> np.uint32(32 - r)))
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x0, x1


def threefry_normals(key_words, k, size: int, dtype):
    r"""``standard_normal(jr.fold_in(key, k), (size,), dtype)`` for many keys at once, bit for bit.

    What :func:`draw_noise` draws with each key, computed from the keys' raw words with the
    written-out hash :func:`_threefry2x32` (partitionable threefry, the JAX default: output word
    c is ``x0 ^ x1`` of the hash of counter ``(0, c)`` under the step key ``fold_in(key, k)``, the
    hash of ``(0, k)``), then ``jax.random.uniform``'s mantissa map to :math:`[-1, 1)` and
    :math:`\sqrt2\,\mathrm{erf}^{-1}`, as ``jax.random.normal`` does (tested equal). About 3x
    faster than ``vmap(jax.random.normal)`` on CPU.

    Args:
        key_words: ``(2, *batch)`` ``uint32``: ``jr.key_data(keys)`` with the word axis first.
        k: the step (folded in like :func:`jax.random.fold_in`).
        size: normals per key.
        dtype: the result's float dtype (drawn in float32, :func:`standard_normal`).

    Returns:
        ``(size, *batch)`` standard normals.
    """
    k0, k1 = key_words[0], key_words[1]
    zero = jnp.zeros_like(k0)
    f0, f1 = _threefry2x32(k0, k1, zero, zero + jnp.asarray(k).astype(jnp.uint32))
    c = lax.broadcasted_iota(jnp.uint32, (size,) + k0.shape, 0)
    o0, o1 = _threefry2x32(f0[None], f1[None], jnp.zeros_like(c), c)
    one = np.float32(1.0)
    lo = np.nextafter(np.float32(-1.0), np.float32(0.0))
    mant = ((o0 ^ o1) >> np.uint32(32 - 23)) | np.array(one).view(np.uint32)
    u = lax.max(lo, (lax.bitcast_convert_type(mant, jnp.float32) - one) * (one - lo) + lo)
    return (np.float32(np.sqrt(2.0)) * lax.erf_inv(u)).astype(dtype)


def _written_out_threefry(key) -> bool:
    """Whether :func:`threefry_normals` reproduces ``jax.random`` for these keys: typed threefry
    keys under the partitionable scheme (the JAX default)."""
    return (jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and str(jr.key_impl(key)) == "threefry2x32"
            and bool(getattr(jax.config, "jax_threefry_partitionable")))


def _mix32(x):
    """``lowbias32`` integer finalizer (C. Wellons' hash-prospector): a bijection of uint32."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def hash_normals(key, k, shape, dtype):
    r"""Counter-based standard normals: hash of (key, step, index) -> uniform -> erf-inverse.

    A cheaper alternative to threefry for the ``hash`` noise mode: two rounds of a 32-bit integer
    hash per number instead of threefry's 20 (measured in the kernel: 1.12e7 against 1.03e7
    agent-steps/s with :func:`threefry_normals`, float64, 8,192 variants). Uniforms have 23 bits, so the normals are
    truncated at :math:`|z| \approx 5.3` (probability ~1e-7). Not cryptographic; its moments and
    independence are checked in the tests. Deterministic in ``(key, k)`` like the default path.
    """
    kd = jr.key_data(key).reshape(-1).astype(jnp.uint32)
    size = int(np.prod(shape))
    idx = jnp.arange(size, dtype=jnp.uint32)
    step = _mix32(jnp.asarray(k).astype(jnp.uint32) * jnp.uint32(0x9E3779B9) ^ kd[0])
    x = _mix32(_mix32(idx + kd[-1]) ^ step)
    u = ((x >> 9).astype(jnp.float32) + 0.5) * jnp.float32(2.0**-23)
    z = jnp.float32(np.sqrt(2.0)) * lax.erf_inv(2.0 * u - 1.0)
    return z.reshape(shape).astype(dtype)


def drawn_channels(cfg: Config, params: Params, vflags: tuple, noise: str) -> tuple:
    """Per noise channel (:data:`_CHANNELS`), whether the batch-level generator must draw it: a
    channel whose std is zero in every variant need not be drawn (its draws would be multiplied
    by 0), nor ``relres`` when every agent's present edge weights are equal in every variant (its
    coefficient is exactly 0, :func:`jaxtvfc.sensors.relative_noise`). Only
    ``independent``/``hash`` skip; host-side.

    Args:
        cfg: the static structure (its neighbour table).
        params: batched Params (leading batch axis).
        vflags: per Params field, whether it varies across the batch.
        noise: one of :data:`NOISE_MODES`.
    """
    if noise not in ("independent", "hash"):
        return (True,) * len(_NOISE_STDS)
    out = [
        bool(np.any(np.asarray(getattr(params, nm)) != 0)) or vflags[Params._fields.index(nm)]
        for nm in _NOISE_STDS
    ]
    i = [c[0] for c in _CHANNELS].index("relres")
    out[i] = out[i] and (vflags[Params._fields.index("edge_weights")] or not _equal_present_weights(cfg, params))
    return tuple(out)


def _equal_present_weights(cfg: Config, params: Params) -> bool:
    """Host-side: in every variant, all present (weight > 0) edges of each agent have one weight."""
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    w = np.asarray(params.edge_weights)[..., eid]  # (B, N, D)
    present = mask & (w > 0)
    top = np.max(np.where(present, w, -np.inf), axis=-1, keepdims=True)
    return bool(np.all(np.where(present, w == top, True)))


def _drawn_prefix(cfg: Config, draw: tuple) -> int:
    """Normals per variant-step the batch draws: the flat layout up to its last drawn channel."""
    sizes = _channel_sizes(cfg)
    last = max((i for i, d in enumerate(draw) if d), default=-1)
    return sum(sizes[: last + 1])


def _batch_noise(cfg: Config, key, k, batch: int, dtype, noise: str, draw: tuple):
    """Step k's noise for a chunk of the batch engine: ``(NoiseSample, batched flag)``.

    Batched samples carry the chunk as their trailing axis (the layout of :mod:`jaxtvfc.engine`).

    * ``common``: ``key`` is one key; ``standard_normal(jr.fold_in(key, k), (size,))``, the very
      draw of :func:`draw_noise`, shared (unbatched) by every variant.
    * ``independent``: ``key`` holds the chunk's ``(B,)`` keys; variant b draws
      ``standard_normal(jr.fold_in(key[b], k), (size,))``, the draw of :func:`draw_noise` with
      ``key[b]`` (:func:`threefry_normals` for threefry keys), cut after the last channel in
      ``draw`` (the channels past it, zero std in every variant, read 0; the cut is a prefix of
      the same stream, so the other numbers are unchanged).
    * ``hash``: like ``independent``, drawn by :func:`hash_normals` from ``key[b]``.

    It is :func:`_batch_sample` of :func:`_batch_draw`: the engine draws step k + 1 while it
    runs step k (the draws ride in the scan's carry, :func:`_batch_draw`).
    """
    return _batch_sample(cfg, _batch_draw(cfg, key, k, noise, draw), batch, dtype, noise)


def _batch_draw(cfg: Config, key, k, noise: str, draw: tuple) -> dict:
    """Step k's raw float32 draws for :func:`_batch_noise` (``{"flat": ..., attack channel: ...}``).

    The batch engine carries them through its scan, drawn one step ahead: a value in the carry is
    a buffer, so the generator runs once per step as its own loop. (Drawn in the step, XLA fuses
    the elementwise generator into each of its consumers, which then all recompute it: 3x slower,
    measured; an ``optimization_barrier`` does not survive the CPU pipeline.)
    """
    if noise not in NOISE_MODES:
        raise ValueError(f"noise must be one of {NOISE_MODES}, got {noise!r}")
    raw = _attack_noise(cfg, key, k, jnp.float32, noise)
    if raw and not cfg.noise and noise != "common":
        raise ValueError("attack channels: noise = false needs noise mode 'common' (one shared draw) here")
    if not cfg.noise:
        return raw
    if noise == "common":
        raw["flat"] = standard_normal(jr.fold_in(key, k), (noise_size(cfg),), jnp.float32)
        return raw
    n_draw = _drawn_prefix(cfg, draw)
    if noise == "independent" and _written_out_threefry(key):
        raw["flat"] = threefry_normals(jnp.moveaxis(jr.key_data(key), -1, 0), k, n_draw, jnp.float32)
    else:
        if noise == "hash":
            one = lambda kv: hash_normals(kv, k, (n_draw,), jnp.float32)  # noqa: E731
        else:
            one = lambda kv: standard_normal(jr.fold_in(kv, k), (n_draw,), jnp.float32)  # noqa: E731
        raw["flat"] = jax.vmap(one, out_axes=-1)(key)
    return raw


def _batch_sample(cfg: Config, raw: dict, batch: int, dtype, noise: str):
    """The :class:`NoiseSample` of raw draws (:func:`_batch_draw`): ``(sample, batched flag)``."""
    extra = {f: x.astype(dtype) for f, x in raw.items() if f != "flat"}
    if not cfg.noise:
        return zero_noise(cfg, dtype)._replace(**extra), False
    flat = raw["flat"].astype(dtype)
    if noise == "common":
        return _split_noise(cfg, flat)._replace(**extra), False
    size = noise_size(cfg)
    if flat.shape[0] < size:
        flat = jnp.concatenate([flat, jnp.zeros((size - flat.shape[0], batch), dtype)])
    return _split_noise(cfg, flat)._replace(**extra), True
