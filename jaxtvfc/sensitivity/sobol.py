"""Global sensitivity: Sobol indices with SALib, the model evaluations batched through our kernel.

SALib does the statistics (STYLE G41: ``SALib.sample.sobol.sample(problem, n)`` -> our batched
kernel -> ``SALib.analyze.sobol.analyze(problem, Y)``; its key names ``S1``, ``ST``, ``S1_conf``,
``ST_conf`` are kept); nothing here estimates an index. The model is any per-sample JAX function
``x (D,) -> scalar``, evaluated as one ``jit(vmap(f))`` per chunk (one compile).

The set: :func:`sobol_indices` with ``second_order=True`` (SALib's ``S2``,
``S2_conf``: Saltelli's cross-sample design, ``n (2D + 2)`` runs), :func:`morris_indices` (elementary
effects screening, SALib's ``mu``, ``mu_star``, ``sigma``, ``mu_star_conf``; ``r (D + 1)`` runs), and
the noise treatment of :func:`scenario_model`: the objective is **averaged** over ``seeds`` noise
draws (common to every sample, so the indices are those of the seed-averaged objective; with
``seeds = 1`` they are those of one fixed draw). :func:`save_samples` writes the sample matrix and
the outputs so that a user can re-analyse them with SALib directly.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

import jaxtvfc.sensitivity.derivatives as S

__all__ = ["evaluate_batched", "morris_indices", "save_samples", "scenario_model", "sobol_indices"]


def evaluate_batched(f: Callable, X: np.ndarray, chunk: int = 4096, dtype=None) -> np.ndarray:
    """``f`` at every row of ``X`` through one compiled ``vmap`` (chunks padded to one shape)."""
    X = np.asarray(X, dtype=float)
    n = X.shape[0]
    chunk = max(1, min(chunk, n))
    fb = jax.jit(jax.vmap(f))
    out = []
    for i in range(0, n, chunk):
        xs = X[i:i + chunk]
        pad = chunk - xs.shape[0]
        if pad:
            xs = np.concatenate([xs, np.repeat(xs[-1:], pad, axis=0)])
        y = np.asarray(jax.device_get(fb(jnp.asarray(xs, dtype))))
        out.append(y[:chunk - pad])
    return np.concatenate(out)


def sobol_indices(problem: dict, f: Callable, n: int, seed: int = 0, chunk: int = 4096, dtype=None,
                  second_order: bool = False):
    """First-order and total (and with ``second_order`` second-order) Sobol indices of ``f`` over
    ``problem`` (SALib's dict: ``num_vars``, ``names``, ``bounds``).

    Returns:
        ``(Si, X, Y)``: SALib's result (a dict-like with ``S1``, ``S1_conf``, ``ST``, ``ST_conf`` and
        ``S2``, ``S2_conf`` (D x D, upper triangle) with ``second_order``), the samples
        ``(n (D + 2), D)`` (``n (2D + 2)`` with ``second_order``) and the evaluations.
    """
    from SALib.analyze import sobol as sobol_analyze
    from SALib.sample import sobol as sobol_sample

    X = sobol_sample.sample(problem, n, calc_second_order=second_order, seed=seed)
    Y = evaluate_batched(f, X, chunk=chunk, dtype=dtype)
    # SALib 1.6 seeds its bootstrap only for a truthy seed (``if seed:``): with seed 0 it draws from
    # NumPy's global generator and the confidence intervals change from run to run. Seed that
    # generator here (and put its state back), so equal inputs give equal bytes.
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        Si = sobol_analyze.analyze(problem, Y, calc_second_order=second_order, seed=seed)
    finally:
        np.random.set_state(state)
    return Si, X, Y


def morris_indices(problem: dict, f: Callable, r: int, levels: int = 4, seed: int = 0, chunk: int = 4096,
                   dtype=None):
    r"""Morris elementary-effects screening of ``f`` over ``problem``: ``r`` trajectories on a
    ``levels``-level grid (SALib ``sample.morris`` / ``analyze.morris``).

    :math:`\mu^*_i` (mean absolute elementary effect) ranks the inputs' influence, :math:`\sigma_i`
    measures interaction or non-linearity (Morris 1991; Campolongo et al. 2007).

    Returns:
        ``(Si, X, Y)``: SALib's result (``mu``, ``mu_star``, ``sigma``, ``mu_star_conf``), the samples
        ``(r (D + 1), D)`` and the evaluations.
    """
    from SALib.analyze import morris as morris_analyze
    from SALib.sample import morris as morris_sample

    X = morris_sample.sample(problem, r, num_levels=levels, seed=seed)
    Y = evaluate_batched(f, X, chunk=chunk, dtype=dtype)
    Si = morris_analyze.analyze(problem, X, Y, num_levels=levels, seed=seed)
    return Si, X, Y


def save_samples(path, problem: dict, X: np.ndarray, Y: np.ndarray, method: str, meta: dict | None = None) -> None:
    """The sample matrix ``X``, the outputs ``Y``, the problem and ``meta`` as one ``.npz`` (atomic)."""
    import json

    from jaxtvfc import io

    with io.atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, X=np.asarray(X), Y=np.asarray(Y), names=np.asarray(problem["names"]),
                     bounds=np.asarray(problem["bounds"], dtype=float), method=np.asarray(method),
                     meta=np.asarray(json.dumps(meta or {})))


def scenario_model(doc: dict, sc, keys: Sequence[str], objective: str, key, temperature: float = 0.01,
                   seeds: int = 1):
    """Per-sample model ``x -> objective`` of a scenario whose scalar keys are set to ``x``.

    With ``seeds > 1`` the objective is averaged over ``seeds`` noise draws split from ``key``
    (the same draws for every sample); ``seeds = 1`` uses ``key`` itself (one fixed draw).

    Raises:
        ScenarioError: on ``--vary``, a key with more than one scalar input (give a scalar key, e.g.
            ``attack[0].delta``).
    """
    from jaxtvfc.errors import ScenarioError

    inputs = S.resolve_keys(doc, sc.params, keys)
    for k in inputs:
        if k.value.size != 1:
            raise ScenarioError("--vary", f"{k.key} holds {k.value.size} numbers: Sobol inputs must be scalar keys "
                                "(e.g. attack[0].delta, gains.kappa_g)")
    S.check_objective(objective)
    split = jax.random.split(key, seeds) if seeds > 1 else None

    def value(x, k) -> jax.Array:
        out = S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, x), k, temperature=temperature)
        return getattr(out, objective)

    def f(x):
        if split is None:
            return value(x, key)
        return jnp.mean(jax.vmap(lambda k: value(x, k))(split))

    return f, inputs
