r"""Batch noise: the noise modes as option objects, and a chunk's draws for the kernels.

One scenario's noise (:mod:`jaxtvfc.noise`: the channel table, :func:`~jaxtvfc.noise.draw_noise`)
is the model's; how a *batch* draws it is the engine's, here. A noise mode is an object carrying
its own rules (:class:`NoiseMode`), so the engine asks the mode instead of branching on a name:

================  ============  ==============  =======================================================
mode              keys          one scenario    draws
================  ============  ==============  =======================================================
``common``        one, shared   yes             ``standard_normal(fold_in(key, k))``, one draw for all
``independent``   one/variant   yes             the same per variant key (:func:`threefry_normals`)
``hash``          one/variant   no              :func:`hash_normals` per variant key (summaries only)
================  ============  ==============  =======================================================

In the per-variant modes variant v has ``draw_key(master, v)`` for its global index v (or the key
given for it) and draws exactly what :func:`jaxtvfc.noise.draw_noise` draws with it (threefry keys,
the default; rbg keys are drawn under ``vmap``, whose bits differ from one key's), so a variant's
numbers are a pure function of (master key, v, k): independent of chunk size, position in the
chunk, padding, device count and sharding. A channel whose std is zero in every variant is not
drawn when it lies past the last drawn channel (:meth:`NoiseMode.drawn`): the generator is a prefix
of the full draw (partitionable threefry, the JAX default, counts each output word from its own
index; tested), so the numbers of the drawn channels do not change.

The kernels draw step k + 1 while they run step k and carry the raw draws in their scan
(:meth:`NoiseMode.draw`, :meth:`NoiseMode.sample`): drawn inside the step, XLA fuses the
elementwise generator into every consumer of its numbers, which then all recompute it (3x slower,
measured, ``docs/bench.md``; an ``optimization_barrier`` does not survive the CPU pipeline).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, Union

import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
from jax import lax

from jaxtvfc.config import Config, Params
from jaxtvfc.engine._batched import variant_keys
from jaxtvfc.engine._options import EngineError
from jaxtvfc.graph import neighbour_table
from jaxtvfc.noise import (
    ATTACK_CHANNELS,
    CHANNELS,
    noise_from_flat,
    noise_size,
    standard_normal,
    threefry2x32_words,
    zero_noise,
)

__all__ = [
    "NOISE_MODES", "CommonNoise", "HashNoise", "IndependentNoise", "NoiseMode", "as_noise", "hash_normals",
    "threefry_normals", "written_out_threefry",
]

_NOISE_STDS = tuple(c[1] for c in CHANNELS)


@dataclasses.dataclass(frozen=True)
class NoiseMode:
    """How a batch draws its noise (a frozen, hashable option: part of the kernel description).

    Class attributes (each mode's rules):
        name: its spelling in ``engine.run(noise=...)`` and ``[sweep] noise``.
        per_variant: one key per variant (else one key shared by the batch).
        one_scenario: every variant's numbers are those of :func:`jaxtvfc.simulate` with its key
            (trajectories can then be recorded with ``jit(vmap(simulate_one))``).
    """

    name: ClassVar[str] = ""
    per_variant: ClassVar[bool] = False
    one_scenario: ClassVar[bool] = True

    def batched(self, cfg: Config) -> bool:
        """Whether the chunk's noise differs per variant (noise on and keys per variant): then the
        attack-free twin reads each variant's own noise and is one per variant."""
        return bool(cfg.noise) and self.per_variant

    def drawn(self, cfg: Config, params: Params, vflags: tuple) -> tuple:
        """Per noise channel (:data:`jaxtvfc.noise.CHANNELS`), whether the chunk must draw it
        (host side; ``params`` batched, leading axis; ``vflags`` per Params field, whether it varies).
        Every channel, unless the mode skips (:class:`IndependentNoise`)."""
        del cfg, params, vflags
        return (True,) * len(CHANNELS)

    def check_key(self, key, batch: int) -> None:
        """Raise :class:`~jaxtvfc.engine.EngineError` for a key (or ``(B,)`` keys) this mode cannot take."""
        if jnp.ndim(key) == 1:
            if not self.per_variant:
                raise EngineError(f"key: noise {self.name!r} takes one key shared by the batch, got an array of keys")
            if key.shape[0] != batch:
                raise EngineError(f"key: {key.shape[0]} per-variant keys for a batch of {batch}")

    def variant_keys(self, key, batch: int):
        """The ``(batch,)`` keys of a trajectory run (each variant's :func:`jaxtvfc.simulate` key)."""
        return jnp.broadcast_to(key, (batch,))

    def draw(self, cfg: Config, key, k, draw: tuple) -> dict:
        """Step k's raw float32 draws (``{"flat": ..., attack channel: ...}``), carried in the scan."""
        del draw
        raw = {field: standard_normal(jr.fold_in(jr.fold_in(key, tag), k), (cfg.n_agents, cfg.dim), jnp.float32)
               for field, _, flag, tag in ATTACK_CHANNELS if getattr(cfg, flag)}
        if cfg.noise:
            raw["flat"] = standard_normal(jr.fold_in(key, k), (noise_size(cfg),), jnp.float32)
        return raw

    def sample(self, cfg: Config, raw: dict, batch: int, dtype):
        """The :class:`~jaxtvfc.noise.NoiseSample` of raw draws (:meth:`draw`): ``(sample, batched)``,
        batched samples with the chunk as their trailing axis."""
        del batch
        extra = {f: x.astype(dtype) for f, x in raw.items() if f != "flat"}
        if not cfg.noise:
            return zero_noise(cfg, dtype)._replace(**extra), False
        return noise_from_flat(cfg, raw["flat"].astype(dtype))._replace(**extra), False


@dataclasses.dataclass(frozen=True)
class CommonNoise(NoiseMode):
    """Common random numbers: one key shared by the batch; every variant (in every chunk) sees
    the draws :func:`jaxtvfc.noise.draw_noise` makes with it. Variants are positively correlated,
    so differences between them have a lower variance (variance reduction), while a Monte Carlo
    average over the batch is one noise realisation."""

    name: ClassVar[str] = "common"


@dataclasses.dataclass(frozen=True)
class IndependentNoise(NoiseMode):
    """One key per variant (threefry): variant v sees exactly what :func:`jaxtvfc.simulate` sees
    with its key. A channel whose std is zero in every variant (or ``relres`` when every agent's
    present edge weights are equal) is not drawn."""

    name: ClassVar[str] = "independent"
    per_variant: ClassVar[bool] = True

    def drawn(self, cfg: Config, params: Params, vflags: tuple) -> tuple:
        """Skips a channel whose draws would be multiplied by 0: a zero std in every variant, or
        ``relres`` when its coefficient is exactly 0 (:func:`jaxtvfc.sensors.relative_noise`)."""
        out = [bool(np.any(np.asarray(getattr(params, nm)) != 0)) or vflags[Params._fields.index(nm)]
               for nm in _NOISE_STDS]
        i = [c[0] for c in CHANNELS].index("relres")
        out[i] = out[i] and (vflags[Params._fields.index("edge_weights")] or not _equal_present_weights(cfg, params))
        return tuple(out)

    def variant_keys(self, key, batch: int):
        """The given ``(B,)`` keys, or ``draw_key(key, v)`` of the variant indices."""
        return key if jnp.ndim(key) == 1 else variant_keys(key, jnp.uint32(0), batch)

    def _normals(self, key, k, n: int):
        """``(n, B)`` float32 normals of step k for the chunk's keys."""
        if written_out_threefry(key):
            return threefry_normals(jnp.moveaxis(jr.key_data(key), -1, 0), k, n, jnp.float32)
        return jax.vmap(lambda kv: standard_normal(jr.fold_in(kv, k), (n,), jnp.float32), out_axes=-1)(key)

    def _attack_normals(self, key, tag: int, k, shape):
        return jax.vmap(lambda kv: standard_normal(jr.fold_in(jr.fold_in(kv, tag), k), shape, jnp.float32),
                        out_axes=-1)(key)

    def draw(self, cfg: Config, key, k, draw: tuple) -> dict:
        """Each variant's draws from its key (``key``: the chunk's ``(B,)`` keys), cut after the
        last channel in ``draw`` (the channels past it read 0; the cut is a prefix of the stream)."""
        raw = {field: self._attack_normals(key, tag, k, (cfg.n_agents, cfg.dim))
               for field, _, flag, tag in ATTACK_CHANNELS if getattr(cfg, flag)}
        if raw and not cfg.noise:
            raise ValueError("attack channels: noise = false needs noise mode 'common' (one shared draw) here")
        if cfg.noise:
            raw["flat"] = self._normals(key, k, _drawn_prefix(cfg, draw))
        return raw

    def sample(self, cfg: Config, raw: dict, batch: int, dtype):
        """Batched (trailing chunk axis); the undrawn channels read 0."""
        if not cfg.noise:
            return super().sample(cfg, raw, batch, dtype)
        extra = {f: x.astype(dtype) for f, x in raw.items() if f != "flat"}
        flat = raw["flat"].astype(dtype)
        size = noise_size(cfg)
        if flat.shape[0] < size:
            flat = jnp.concatenate([flat, jnp.zeros((size - flat.shape[0], batch), dtype)])
        return noise_from_flat(cfg, flat)._replace(**extra), True


@dataclasses.dataclass(frozen=True)
class HashNoise(IndependentNoise):
    """Like ``independent`` (the same per-variant keys and skipped channels), drawn by
    :func:`hash_normals`: cheaper, not threefry's numbers, so no one-scenario counterpart
    (summaries only)."""

    name: ClassVar[str] = "hash"
    one_scenario: ClassVar[bool] = False

    def _normals(self, key, k, n: int):
        return jax.vmap(lambda kv: hash_normals(kv, k, (n,), jnp.float32), out_axes=-1)(key)

    def _attack_normals(self, key, tag: int, k, shape):
        return jax.vmap(lambda kv: hash_normals(jr.fold_in(kv, tag), k, shape, jnp.float32), out_axes=-1)(key)


_MODES = (CommonNoise(), IndependentNoise(), HashNoise())
NOISE_MODES = tuple(m.name for m in _MODES)
"""The noise modes' names, one vocabulary for sweep specs (``[sweep] noise``), the sweep and
sensitivity pipelines and the batch engine (``noise=``)."""


def as_noise(noise: Union[str, NoiseMode]) -> NoiseMode:
    """A mode's name or a :class:`NoiseMode` -> the :class:`NoiseMode`.

    Raises:
        EngineError: naming ``noise`` and the allowed values.
    """
    if isinstance(noise, NoiseMode) and noise.name in NOISE_MODES:
        return noise
    for mode in _MODES:
        if noise == mode.name:
            return mode
    raise EngineError(f"noise: one of {', '.join(NOISE_MODES)}, got {noise!r}")


def _equal_present_weights(cfg: Config, params: Params) -> bool:
    """Host-side: in every variant, all present (weight > 0) edges of each agent have one weight."""
    _, eid, mask = neighbour_table(cfg.n_agents, cfg.edges)
    w = np.asarray(params.edge_weights)[..., eid]  # (B, N, D)
    present = mask & (w > 0)
    top = np.max(np.where(present, w, -np.inf), axis=-1, keepdims=True)
    return bool(np.all(np.where(present, w == top, True)))


def _drawn_prefix(cfg: Config, draw: tuple) -> int:
    """Normals per variant-step the batch draws: the flat layout up to its last drawn channel."""
    per = cfg.n_agents * cfg.dim  # every channel is (N, n)
    last = max((i for i, d in enumerate(draw) if d), default=-1)
    return per * (last + 1)


_threefry2x32 = threefry2x32_words
"""The written-out hash (:func:`jaxtvfc.noise.threefry2x32_words`, shared with the host key rule):
JAX lowers the primitive on CPU as a 5-trip rolled loop, each trip a pass over memory; unrolled,
XLA fuses the whole hash and what consumes it into one loop."""


def threefry_normals(key_words, k, size: int, dtype):
    r"""``standard_normal(jr.fold_in(key, k), (size,), dtype)`` for many keys at once, bit for bit.

    What :func:`jaxtvfc.noise.draw_noise` draws with each key, computed from the keys' raw words
    with the written-out hash :func:`_threefry2x32` (partitionable threefry, the JAX default: output
    word c is ``x0 ^ x1`` of the hash of counter ``(0, c)`` under the step key ``fold_in(key, k)``,
    the hash of ``(0, k)``), then ``jax.random.uniform``'s mantissa map to :math:`[-1, 1)` and
    :math:`\sqrt2\,\mathrm{erf}^{-1}`, as ``jax.random.normal`` does (tested equal). About 3x
    faster than ``vmap(jax.random.normal)`` on CPU.

    Args:
        key_words: ``(2, *batch)`` ``uint32``: ``jr.key_data(keys)`` with the word axis first.
        k: the step (folded in like :func:`jax.random.fold_in`).
        size: normals per key.
        dtype: the result's float dtype (drawn in float32, :func:`jaxtvfc.noise.standard_normal`).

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


def written_out_threefry(key) -> bool:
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
    agent-steps/s with :func:`threefry_normals`, float64, 8,192 variants). Uniforms have 23 bits, so
    the normals are truncated at :math:`|z| \approx 5.3` (probability ~1e-7). Not cryptographic; its
    moments and independence are checked in the tests. Deterministic in ``(key, k)``.
    """
    kd = jr.key_data(key).reshape(-1).astype(jnp.uint32)
    size = int(np.prod(shape))
    idx = jnp.arange(size, dtype=jnp.uint32)
    step = _mix32(jnp.asarray(k).astype(jnp.uint32) * jnp.uint32(0x9E3779B9) ^ kd[0])
    x = _mix32(_mix32(idx + kd[-1]) ^ step)
    u = ((x >> 9).astype(jnp.float32) + 0.5) * jnp.float32(2.0**-23)
    z = jnp.float32(np.sqrt(2.0)) * lax.erf_inv(2.0 * u - 1.0)
    return z.reshape(shape).astype(dtype)
