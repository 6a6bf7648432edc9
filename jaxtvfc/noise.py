r"""Measurement noise: the channel table, the key rule, and one scenario's draws.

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
(:meth:`jaxtvfc.engine._noise.NoiseMode.drawn`). One step consumes :func:`noise_size` standard normals, laid out flat in
that order (this module owns the one table, :data:`CHANNELS`).

Attack channels (:data:`ATTACK_CHANNELS`) are the attacks' own streams, not measurement noise:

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

One scenario's noise is this module's (what :func:`jaxtvfc.simulate` draws); how a batch draws
it (the noise modes ``common``, ``independent``, ``hash``, the written-out threefry and the counter
hash, the draws of a whole chunk at once) is the engine's (:mod:`jaxtvfc.engine._noise`), from the
same tables and the one key rule (:func:`draw_key`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax.typing import ArrayLike

from jaxtvfc._types import AgentVector, Array, Float
from jaxtvfc.config import Config

__all__ = [
    "ATTACK_CHANNELS",
    "CHANNELS",
    "NoiseSample",
    "draw_noise",
    "draw_key",
    "master_key",
    "noise_from_flat",
    "noise_size",
    "standard_normal",
    "zero_noise",
]


def draw_key(key, draw: ArrayLike, variant: ArrayLike = 0):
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

    host = _host_draw_key(key, draw, variant)
    if host is not None:
        return host
    d, v = jnp.broadcast_arrays(jnp.asarray(draw, jnp.uint32), jnp.asarray(variant, jnp.uint32))
    data = jr.key_data(key)
    impl = jr.key_impl(key)

    def one(vi, di):
        return jexr.threefry_2x32(data, jnp.stack([vi, di]))

    if d.ndim == 0:
        return jr.wrap_key_data(one(v, d), impl=impl)
    out = jax.vmap(one)(v.reshape(-1), d.reshape(-1))
    return jr.wrap_key_data(out.reshape(d.shape + (2,)), impl=impl)


def master_key(seed: int):
    """``jr.key(seed)``, the sweep's master key, built on the host for ``0 <= seed < 2**31``
    (its key data is ``(0, seed)`` in both precisions: no small program compiled; tested against
    ``jr.key``); other seeds go to ``jr.key``."""
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and 0 <= int(seed) < 2**31:
        return jr.wrap_key_data(np.asarray([0, int(seed)], np.uint32), impl="threefry2x32")  # pyright: ignore[reportArgumentType]
    return jr.key(seed)


_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_TRACER = jax.core.Tracer  # pyright: ignore[reportAttributeAccessIssue]


def threefry2x32_words(k0, k1, x0, x1):
    """Threefry-2x32, 20 rounds (Salmon et al., SC'11): JAX's counter hash, written out.

    The very function of ``jax.random``'s ``threefry2x32`` primitive (the same rotations, key
    schedule and round count, so the same bits; tested against it and against an independent
    scalar reference, ``tests/test_noise.py``). Arguments are ``uint32`` arrays of broadcastable
    shapes, NumPy or JAX: the host's key rule (:func:`draw_key` on concrete keys) and the batch
    engine's per-variant draws (``jaxtvfc.engine._noise.threefry_normals``, where the unrolled
    hash fuses with what consumes it) both call it.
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


def _host_draw_key(key, draw, variant):
    """:func:`draw_key` on the host (NumPy) for a concrete threefry key and concrete indices in
    ``[0, 2**32)``: no small program compiled per call; else None (then JAX computes it)."""
    if any(isinstance(x, _TRACER) for x in (key, draw, variant)):
        return None
    if str(jr.key_impl(key)) != "threefry2x32" or jnp.ndim(key) != 0:
        return None
    d, v = np.asarray(draw), np.asarray(variant)
    for a in (d, v):
        if a.dtype.kind not in "iu" or (a.size and (a.min() < 0 or a.max() >= 2**32)):
            return None
    d, v = np.broadcast_arrays(d.astype(np.uint32), v.astype(np.uint32))
    k0, k1 = np.asarray(jr.key_data(key), np.uint32)
    with np.errstate(over="ignore"):
        y0, y1 = threefry2x32_words(k0, k1, v, d)
    return jr.wrap_key_data(np.stack([y0, y1], axis=-1).astype(np.uint32), impl="threefry2x32")  # pyright: ignore[reportArgumentType]


class NoiseSample(NamedTuple):
    """Standard-normal draws of one step (scaled by the ``noise_*`` stds when sensing)."""

    gps: AgentVector
    vel: AgentVector
    rel: AgentVector
    relvel: AgentVector
    relres: AgentVector
    walk: Optional[AgentVector] = None


CHANNELS = (
    ("gps", "noise_gps"),
    ("vel", "noise_vel"),
    ("rel", "noise_rel"),
    ("relvel", "noise_relvel"),
    ("relres", "noise_rel"),
)
"""The channel table, in the flat layout's order: ``(NoiseSample field, Params standard deviation)``;
every channel is ``(N, n)``."""
ATTACK_CHANNELS = (("walk", "attack_walk_intensity", "attack_walk", 0x57414C4B),)
"""The attack channels: ``(NoiseSample field, Params scale, Config flag, stream tag of its own key)``."""
assert tuple(c[0] for c in CHANNELS + ATTACK_CHANNELS) == NoiseSample._fields


def _attack_noise(cfg: Config, key, k, dtype) -> dict:
    """Step k's draws of the attack channels whose Config flag is set (``{field: array}``), as
    :func:`draw_noise` makes them for one scenario."""
    return {field: standard_normal(jr.fold_in(jr.fold_in(key, tag), k), (cfg.n_agents, cfg.dim), dtype)
            for field, _, flag, tag in ATTACK_CHANNELS if getattr(cfg, flag)}


def _channel_shapes(cfg: Config) -> tuple:
    """Shape of each channel of one step, in the flat layout's order."""
    return tuple((cfg.n_agents, cfg.dim) for _ in CHANNELS)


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


def noise_from_flat(cfg: Config, flat: Float[Array, "size ..."]) -> NoiseSample:
    """Split :func:`noise_size` normals (a flat vector, or ``(noise_size, *tail)`` with trailing
    axes kept last, e.g. a batch) into a :class:`NoiseSample`."""
    return _split_noise(cfg, flat)


def zero_noise(cfg: Config, dtype) -> NoiseSample:
    """An all-zero sample (noise-free runs), the attack channels ``cfg`` draws included (as zeros)."""
    zeros = {field: jnp.zeros((cfg.n_agents, cfg.dim), dtype)
             for field, _, flag, _ in ATTACK_CHANNELS if getattr(cfg, flag)}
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
