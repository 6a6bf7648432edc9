"""Global sensitivity: Sobol indices with SALib, the model evaluations batched through our kernel.

SALib does the statistics (STYLE G41: ``SALib.sample.sobol.sample(problem, n)`` -> our batched
kernel -> ``SALib.analyze.sobol.analyze(problem, Y)``; its key names ``S1``, ``ST``, ``S1_conf``,
``ST_conf`` are kept); nothing here estimates an index. The model is any per-sample JAX function
``x (D,) -> scalar``, evaluated as one ``jit(vmap(f))`` per chunk (one compile).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxtvfc.sensitivity import derivatives as S

__all__ = ["evaluate_batched", "scenario_model", "sobol_indices"]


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


def sobol_indices(problem: dict, f: Callable, n: int, seed: int = 0, chunk: int = 4096, dtype=None):
    """First-order and total Sobol indices of ``f`` over ``problem`` (SALib's dict: ``num_vars``,
    ``names``, ``bounds``).

    Returns:
        ``(Si, X, Y)``: SALib's result (a dict-like with ``S1``, ``S1_conf``, ``ST``, ``ST_conf``), the
        samples ``(n (D + 2), D)`` and the evaluations.
    """
    from SALib.analyze import sobol as sobol_analyze
    from SALib.sample import sobol as sobol_sample

    X = sobol_sample.sample(problem, n, calc_second_order=False, seed=seed)
    Y = evaluate_batched(f, X, chunk=chunk, dtype=dtype)
    Si = sobol_analyze.analyze(problem, Y, calc_second_order=False, seed=seed)
    return Si, X, Y


def scenario_model(doc: dict, sc, keys: Sequence[str], objective: str, key, temperature: float = 0.01):
    """Per-sample model ``x -> objective`` of a scenario whose scalar keys are set to ``x``.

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
    idx = S.OBJECTIVES.index(objective)

    def f(x):
        return S.run_objectives(sc.config, S.apply_inputs(sc.params, inputs, x), key, temperature=temperature)[idx]

    return f, inputs
