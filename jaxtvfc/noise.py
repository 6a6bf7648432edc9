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
same tables and the same key rule (:func:`fold_key`).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import jax.random as jr

from jaxtvfc._types import AgentVector, Array, Float
from jaxtvfc.config import Config

__all__ = [
    "ATTACK_CHANNELS",
    "CHANNELS",
    "NoiseSample",
    "draw_noise",
    "fold_key",
    "noise_from_flat",
    "noise_size",
    "standard_normal",
    "zero_noise",
]


def fold_key(key, *index):
    r"""The key of a stream index: ``jr.fold_in(... jr.fold_in(key, i_1) ..., i_m)``.

    The one rule for per-draw and per-variant noise keys. A sweep's draw d of master seed s has
    :math:`k_d = \mathrm{fold\_in}(\mathrm{key}(s), d)` (``fold_key(jr.key(s), d)``; the key of
    every variant under ``common`` noise) and its variant v under ``independent`` noise
    :math:`k_{d,v} = \mathrm{fold\_in}(k_d, v)` (``fold_key(jr.key(s), d, v)``); the batch engine
    gives variant v of a master key the key ``fold_key(key, v)``.

    Args:
        key: a typed PRNG key (``jr.key(seed)``).
        *index: non-negative integers or integer arrays (broadcast together), folded in in order.

    Returns:
        one key for scalar indices, else an array of keys of the indices' broadcast shape.
    """
    if not index:
        return key
    idx = jnp.broadcast_arrays(*(jnp.asarray(i, jnp.uint32) for i in index))
    if idx[0].ndim == 0:
        for i in idx:
            key = jr.fold_in(key, i)
        return key
    shape = idx[0].shape

    def one(*ix):
        k = key
        for i in ix:
            k = jr.fold_in(k, i)
        return k

    return jax.vmap(one)(*(i.reshape(-1) for i in idx)).reshape(shape)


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
