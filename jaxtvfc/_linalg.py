"""Closed-form algebra on tiny symmetric matrices (n in {1, 2, 3}), batched over leading axes.

STYLE C15 / H: ``jnp.linalg`` on vmapped batches of 2x2/3x3 blocks is slow and can hang on large
batches, so inverses and determinants are written out (adjugate / cofactor expansion). Inputs are
symmetric positive definite (information and covariance matrices); results are symmetrized.
"""

from __future__ import annotations

import jax.numpy as jnp


def symmetrize(a):
    """``(a + a^T) / 2`` over the last two axes."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def det(a):
    """Determinant of ``(..., n, n)`` for n <= 3."""
    n = a.shape[-1]
    if n == 1:
        return a[..., 0, 0]
    if n == 2:
        return a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    if n == 3:
        return (
            a[..., 0, 0] * (a[..., 1, 1] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 1])
            - a[..., 0, 1] * (a[..., 1, 0] * a[..., 2, 2] - a[..., 1, 2] * a[..., 2, 0])
            + a[..., 0, 2] * (a[..., 1, 0] * a[..., 2, 1] - a[..., 1, 1] * a[..., 2, 0])
        )
    raise ValueError(f"closed-form det supports n <= 3, got {n}")


def adjugate(a):
    """Adjugate (transposed cofactor matrix) of ``(..., n, n)`` for n <= 3."""
    n = a.shape[-1]
    if n == 1:
        return jnp.ones_like(a)
    if n == 2:
        row0 = jnp.stack([a[..., 1, 1], -a[..., 0, 1]], axis=-1)
        row1 = jnp.stack([-a[..., 1, 0], a[..., 0, 0]], axis=-1)
        return jnp.stack([row0, row1], axis=-2)
    if n == 3:

        def m(i, j):
            return a[..., i, j]

        c = [
            [m(1, 1) * m(2, 2) - m(1, 2) * m(2, 1), m(0, 2) * m(2, 1) - m(0, 1) * m(2, 2),
             m(0, 1) * m(1, 2) - m(0, 2) * m(1, 1)],
            [m(1, 2) * m(2, 0) - m(1, 0) * m(2, 2), m(0, 0) * m(2, 2) - m(0, 2) * m(2, 0),
             m(0, 2) * m(1, 0) - m(0, 0) * m(1, 2)],
            [m(1, 0) * m(2, 1) - m(1, 1) * m(2, 0), m(0, 1) * m(2, 0) - m(0, 0) * m(2, 1),
             m(0, 0) * m(1, 1) - m(0, 1) * m(1, 0)],
        ]
        return jnp.stack([jnp.stack(r, axis=-1) for r in c], axis=-2)
    raise ValueError(f"closed-form adjugate supports n <= 3, got {n}")


def spd_inv(a):
    """Inverse of symmetric positive-definite ``(..., n, n)`` (n <= 3), symmetrized."""
    return symmetrize(adjugate(a) / det(a)[..., None, None])


def spd_logdet(a):
    """``log det a`` for symmetric positive-definite ``(..., n, n)`` (n <= 3)."""
    return jnp.log(det(a))


def matvec(a, x):
    """``a @ x`` over the last axes: ``(..., n, n) x (..., n) -> (..., n)``."""
    return jnp.einsum("...ij,...j->...i", a, x)


def quad(a, x):
    """``x^T a x``: ``(..., n, n), (..., n) -> (...)``."""
    return jnp.einsum("...i,...ij,...j->...", x, a, x)


def trace_prod(a, b):
    """``tr(a b)`` for ``(..., n, n)`` pairs."""
    return jnp.einsum("...ij,...ji->...", a, b)


def safe_norm(x, axis=-1):
    """Euclidean norm with a gradient of 0 (not NaN) at the origin (double ``where``)."""
    sq = small_sum(x * x, axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


# Small static axes (neighbour slots D, space n), unrolled (performance, STYLE H). Under the
# batch-last vmap of :mod:`jaxtvfc.engine` a ``reduce`` or ``dot`` over a tiny axis ends an XLA
# fusion (and a ``dot`` forces a batch-major relayout with transposes), while slices and adds fuse
# into one elementwise loop over the batch. Same sums, same order of additions up to rounding.


def small_sum(x, axis):
    """``jnp.sum(x, axis)`` over a small static axis, written as unrolled adds of slices."""
    axis = axis % x.ndim
    size = x.shape[axis]
    if size == 0:
        return jnp.sum(x, axis=axis)
    idx = [slice(None)] * x.ndim
    idx[axis] = 0
    out = x[tuple(idx)]
    for s in range(1, size):
        idx[axis] = s
        out = out + x[tuple(idx)]
    return out


def agent_matvec(a, x):
    """``einsum("iab,ib->ia", a, x)``: one small ``(n, n)`` matrix per agent, unrolled.

    Row by row the products and sums of :func:`small_sum` over the last axis, unrolled, so a
    per-agent stack of equal matrices gives bit-identical rows.
    """
    rows = [small_sum(a[:, i, :] * x, -1) for i in range(a.shape[-2])]
    return jnp.stack(rows, axis=-1)


def slot_dot(w, x):
    """``einsum("is,isd->id", w, x)``: weighted sum over the (small) neighbour-slot axis."""
    return small_sum(w[..., None] * x, 1)


def reached(t, t_on):
    r"""``t >= t_on`` for a step time ``t = k dt``, exact on the step grid.

    ``k dt`` is rounded: for ``t_on`` a multiple of ``dt`` in exact arithmetic, ``fl(k dt)`` may fall
    one ulp short of ``fl(t_on)`` (``0.09 + 0.01 < 0.1`` in float64, ``5 x 0.01f < 0.05f`` in
    float32) and the switch would come one step late. A tolerance of 64 ulps of ``t_on`` (far below
    any step) makes the switch land on step ``k = t_on / dt`` exactly. ``t_on = inf`` is never
    reached. The one rule of every time switch on the step grid: the tuning start
    (:func:`jaxtvfc.controller.reached`), the attack windows (:func:`jaxtvfc.attacks.attack_active`)
    and the metric windows (:func:`jaxtvfc.metrics.metrics_step`).
    """
    t = jnp.asarray(t)
    t_on = jnp.asarray(t_on)
    scale = jnp.where(jnp.isfinite(t_on), jnp.maximum(1.0, jnp.abs(t_on)), 1.0)
    return t >= t_on - 64 * jnp.finfo(t.dtype).eps * scale
