"""The attack-free twin's groups and the host side of one chunk.

The twin (the same closed loop with every attack field neutral, :func:`jaxtvfc.attacks.attack_free`)
depends on the noise draw and the non-attack numbers only: it is computed once per group of
variants sharing both (:func:`twin_groups`) and its index gathered to the group's variants.
:func:`chunk_inputs` lays out one chunk for the kernels: the attacked system's Params, the twin
groups' Params, the gather indices, and (optionally) the shared leaves as compile-time constants
(:class:`Fixed`).
"""

from __future__ import annotations

from typing import Optional, Union

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

from jaxtvfc import attacks, kinds
from jaxtvfc.config import Config, Params
from jaxtvfc.engine._batched import batch_size, kernel_layout
from jaxtvfc.engine._noise import NoiseMode, as_noise

__all__ = ["Fixed", "chunk_inputs", "first_active", "twin_groups", "twin_skip_exact", "unpaired_rbar"]


def unpaired_rbar(index_mean, reference_mean, *, axis: int = -1, shift: int = 1) -> np.ndarray:
    r"""Rbar_s^exp against an *unpaired* reference (host side; ``eq:def:RS:exp``).

    The engine's ``modified_restoration`` divides each run by its attack-free twin on the same
    noise (paired), which removes the flight-to-flight variability by construction. The paper's
    Table I divides two separate flights. This is that reading: run s of the attacked case against
    the attack-free run of seed s + ``shift`` (mod S, along ``axis``), an independent noise draw,

    .. math:: \bar R_s^{unp}(s) = 1 - \int_W I_s\,dt \Big/ \int_W I^{ref}_{s + shift}\,dt
              = 1 - \bar I_s / \bar I^{ref}_{s + shift},

    with :math:`\bar I` the mean index on the window (``mean_index_window``; both runs share the
    window, so the ratio of means is the ratio of integrals). Every attack-free run is used once,
    so the mean over seeds is an unbiased pairing of independent flights; its spread over seeds
    holds the attack-free run's variability, which the paired number cancels.

    Args:
        index_mean: the attacked runs' mean index on the window, seeds along ``axis``.
        reference_mean: the attack-free runs' mean index on the window (the twins', or a separate
            attack-free case's), the same seeds along ``axis``.
        shift: seed offset of the reference (0 = paired; >= 1: independent).
    """
    a = np.asarray(index_mean, dtype=float)
    b = np.roll(np.asarray(reference_mean, dtype=float), -int(shift), axis=axis)
    return 1.0 - a / b


def twin_skip_exact(cfg: Config, noise: NoiseMode, baked: bool = False) -> bool:
    r"""Whether the twin of a per-variant noise chunk may start at the chunk's first attack onset.

    With noise per variant the twin is one per variant and costs as much as the attacked system.
    Before the first step :math:`k_0` at which any agent of any variant is attacked
    (``attack_active > 0``, :func:`first_active`), the attacked system and its twin are the same
    closed loop on the same inputs, so the twin's state at :math:`k_0` *is* the attacked one's and
    its index before :math:`k_0` is the attacked index: the kernels run the attacked lanes alone up
    to :math:`k_0` (the metrics reading their own index as the reference), then copy the state into
    the twin's lanes and run both. Exact (bit for bit) when every attack-field read of the loop
    before the onset is multiplied by the window indicator 0 (reasoning, per kind; tested on the
    engine matrix, both engines, every built-in kind, onsets at the start, inside and after the
    horizon):

    * the deception formula (additive, hybrid, unstable, u_hybrid, ramp, custom;
      ``eq:deception_attack``): :func:`jaxtvfc.attacks.deceive` returns
      :math:`x + 0\,(\hat x - x) = x`, the twin's :math:`x + 0\,(x - x) = x` (for a finite
      spoof and a true position that is not :math:`-0.0`, whose zero sign could flip);
      the attacker's :math:`\xi` (``attack_xi_nominal``) enters only that product;
    * random walk: its bias moves only where the window is active (``walk_step``), so it is 0 in
      both, and the reading adds :math:`0 \cdot 0`; the walk channel is drawn from the variant's
      key for both;
    * replay: the buffer stores the true sensed positions (the same in both); the delayed read
      (``attack_delay``) enters only the formula's product with 0;
    * stealthy drift: its bias moves only where active with a target > 0 (``stealth_step``), so it
      is 0 in both; the filter prediction and budget it computes change no state;
    * the built-in detectors and control laws read no attack field (the stealth budget is read by
      the attack stage only).

    A plug-in kind (:mod:`jaxtvfc.extend`: a detector or control law may read attack numbers, an
    attack's own state may evolve before its window) is not covered by this proof: a Config that
    compiles one in runs the twin from step 0. Nor is a scalarized kernel with the shared leaves
    ``baked`` in as constants (``Engine(bake_shared=True)``, the sweep's): there the twin's own
    pre-onset run and the attacked one's were measured to differ in the last bit (1 ulp, 2.2e-16,
    in ``robustness_mdd`` and ``auc`` of the headline group under independent noise, 264 variants,
    120 steps, onsets inside the run; the traced kernel gave identical numbers there), so a baked
    kernel runs the twin from step 0 too.
    """
    return bool(cfg.reference_twin) and noise.batched(cfg) and not kinds.uses_plugins(cfg) and not baked


def first_active(cfg: Config, params: Params, batched: tuple, batch: int, k):
    r"""Whether any agent of any variant of the chunk is attacked at step k (kernel-layout
    ``params``: batched leaves batch-last): :func:`jaxtvfc.attacks.attack_active` at
    :math:`t_k = k\,\Delta t`, the time the sensors use."""
    dtype = params.x0.dtype
    t = k.astype(dtype) * jnp.asarray(cfg.dt, dtype)
    axes = Params(*[-1 if v else None for v in batched])  # pyright: ignore[reportArgumentType]
    active = jax.vmap(lambda p: attacks.attack_active(p, t), in_axes=(axes,), axis_size=batch)(params)
    return jnp.any(active > 0)


class Fixed:
    """The shared Params leaves of a chunk (attacked system and twin) as compile-time constants,
    hashable by value: a static argument of the scalarized kernel, which substitutes them for the
    traced leaves, so that :mod:`jaxtvfc.engine._soa` sees NumPy constants and resolves every
    operation on them alone while tracing (a select on a constant predicate is a choice, not a
    batched select of both branches)."""

    def __init__(self, params: Params, batched: tuple, twin_params: Params, twin_batched: tuple):
        self.own = tuple((f, np.asarray(x)) for f, x, v in zip(Params._fields, params, batched) if not v)
        # The twin's attack fields are replaced by neutral constants (:func:`attacks.attack_free`):
        # their values are irrelevant, left traced so that they do not make chunks differ.
        self.twin = tuple((f, np.asarray(x)) for f, x, v in zip(Params._fields, twin_params, twin_batched)
                          if not v and f not in attacks.ATTACK_FIELDS)
        self._key = tuple((f, a.dtype.str, a.shape, a.tobytes()) for f, a in self.own + self.twin)
        self._hash = hash(self._key)

    def __hash__(self):
        return self._hash

    def __eq__(self, other):
        return isinstance(other, Fixed) and self._key == other._key

    def apply(self, params: Params, twin_params: Params):
        """The kernel's Params with the constants in place of the traced shared leaves."""
        return params._replace(**dict(self.own)), twin_params._replace(**dict(self.twin))


def twin_groups(params: Params, batched: tuple, per_variant_noise: bool):
    """Group the variants of a chunk by their twin's numbers (host side).

    The twin depends on the noise draw and the non-attack numbers only. Returns
    ``(groups, representative indices, gidx)``: one group when nothing the twin reads varies,
    the identity when the noise is per variant.
    """
    B = batch_size(params)
    if per_variant_noise:
        return B, np.arange(B), np.arange(B)
    cols = [np.asarray(leaf).reshape(B, -1) for name, v, leaf in zip(Params._fields, batched, params)
            if v and name not in attacks.ATTACK_FIELDS]
    if not cols:
        return 1, np.zeros(1, int), np.zeros(B, int)
    rows = np.concatenate(cols, axis=1)
    _, rep, inv = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    return int(rep.size), rep, inv.reshape(-1)


def chunk_inputs(cfg: Config, p: Params, batched: tuple, noise: Union[str, NoiseMode], bake: bool = False):
    """Host side of one chunk: kernel-layout arrays ``(params, twin_params, gidx)`` and the static
    layout ``(groups, gather, twin_batched, fixed)``: the twin's (:func:`twin_groups`), and with
    ``bake`` the shared leaves as constants (:class:`Fixed`, else None)."""
    B = batch_size(p)
    nb = as_noise(noise).batched(cfg)
    groups, rep, gidx = twin_groups(p, batched, nb)
    non_attack = tuple(v and f not in attacks.ATTACK_FIELDS for f, v in zip(Params._fields, batched))
    if nb:  # the twin reads each variant's noise: one per variant
        tbatched, tp, gather = non_attack, p, False
    else:
        # One twin per group, at least 2 (the last repeated) and always gathered by ``gidx``: the
        # twin's index reaches the variants by one code path for every group count (also for a
        # chunk that holds one group, or when no non-attack number varies: one twin shared by
        # the chunk). A single twin lane read as a shared scalar was measured 6x slower: XLA
        # fuses the lane's whole computation into every consumer of the scalar.
        rep = np.concatenate([rep, np.repeat(rep[-1:], max(0, 2 - groups))])
        groups, gather = int(rep.size), True
        tbatched = non_attack if any(non_attack) else (False,) * len(batched)
        tp = jtu.tree_map(lambda x: np.asarray(x)[rep], p) if any(non_attack) else \
            jtu.tree_map(lambda x: np.asarray(x)[:1], p)
    arrays = (kernel_layout(p, batched), kernel_layout(tp, tbatched), np.asarray(gidx, np.int32))
    fixed: Optional[Fixed] = Fixed(arrays[0], batched, arrays[1], tbatched) if bake else None
    return arrays, (groups if not nb else B, gather, tbatched, fixed)
