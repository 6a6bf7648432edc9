"""Shared test helpers: the one dtype-keyed tolerance table (STYLE D20), tree comparisons, and a
runner that feeds pre-sampled noise to the JAX kernel (for the NumPy-reference tests and benchmarks).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

# JAX vs an independent NumPy computation of the same thing (STYLE D20: f64 ~ 1e-10, f32 ~ 1e-5).
# Closed-loop trajectories compound a few hundred steps of round-off, hence rtol 1e-9 in f64.
_TOLERANCE = {
    np.dtype(np.float64): dict(rtol=1e-9, atol=1e-10),
    np.dtype(np.float32): dict(rtol=1e-5, atol=1e-6),
}


def tol(dtype) -> dict:
    """``dict(rtol=..., atol=...)`` for comparing results computed in ``dtype``."""
    return dict(_TOLERANCE[np.dtype(dtype)])


def _leaves_with_paths(tree):
    return jtu.tree_flatten_with_path(tree)[0]


def tree_allclose(a, b, *, rtol: float | None = None, atol: float | None = None, dtype=np.float64) -> bool:
    """Whether two pytrees have the same structure and allclose leaves (bools/ints: equal)."""
    try:
        assert_tree_allclose(a, b, rtol=rtol, atol=atol, dtype=dtype)
    except AssertionError:
        return False
    return True


def assert_tree_allclose(
    a, b, *, rtol: float | None = None, atol: float | None = None, dtype=np.float64, name: str = ""
) -> None:
    """Assert two pytrees agree leaf by leaf, naming the first differing leaf.

    Float leaves use ``|a - b| <= atol + rtol |b|`` (tolerances default to :func:`tol`); bool and
    integer leaves must be equal.
    """
    t = tol(dtype)
    rtol = t["rtol"] if rtol is None else rtol
    atol = t["atol"] if atol is None else atol
    la, lb = _leaves_with_paths(a), _leaves_with_paths(b)
    sa = [jtu.keystr(k) for k, _ in la]
    sb = [jtu.keystr(k) for k, _ in lb]
    assert sa == sb, f"{name}: tree structures differ: {sa} vs {sb}"
    for (path, x), (_, y) in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        where = f"{name}{jtu.keystr(path)}"
        assert x.shape == y.shape, f"{where}: shape {x.shape} vs {y.shape}"
        if x.dtype.kind in "biu" and y.dtype.kind in "biu":
            np.testing.assert_array_equal(x, y, err_msg=where)
        else:
            np.testing.assert_allclose(
                np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=rtol, atol=atol, err_msg=where
            )


# --------------------------------------------------------------------------------------------
# The JAX kernel on given noise
# --------------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("cfg", "n_steps"))
def _kernel(cfg, params, noise, n_steps):
    from jaxtvfc import metrics
    from jaxtvfc._simulate import init_sim, run_scan
    from jaxtvfc.noise import NoiseSample

    def noise_fn(k):
        return NoiseSample(
            gps=noise["gps"][k], vel=noise["vel"][k], rel=noise["rel"][k], relvel=noise["relvel"][k],
            relres=noise["relres"][k],
        )

    final, outs = run_scan(cfg, params, init_sim(cfg, params), noise_fn, n_steps, 1)
    return outs, metrics.finalize(cfg, params, final.metrics, n_steps), final


def run_kernel(cfg, params, noise: dict, n_steps: int | None = None, *, device: bool = False) -> dict:
    """Run ``jaxtvfc._simulate.run_scan`` (every step recorded) on pre-sampled standard normals.

    Args:
        cfg, params: the scenario (Params leaves in the dtype to run in).
        noise: ``gps, vel, rel, relvel, relres`` ``(T, N, n)`` arrays (e.g. from
            ``tests.reference.closed_loop_np.standard_noise``); zeros are used when ``cfg.noise``
            is false, as :func:`jaxtvfc.noise.draw_noise` does.
        n_steps: steps to run (default ``cfg.n_steps``).
        device: return the raw device pytrees ``(StepOut, Summary, final SimState)`` instead.

    Returns:
        Host dict of per-step arrays (the ``StepOut`` fields) plus ``summary`` (``Summary`` fields).
    """
    n_steps = cfg.n_steps if n_steps is None else n_steps
    dtype = params.x0.dtype
    arrays = {k: jnp.asarray(np.asarray(v)[:n_steps], dtype) for k, v in noise.items()}
    if not cfg.noise:
        arrays = {k: jnp.zeros_like(v) for k, v in arrays.items()}
    outs, summary, final = _kernel(cfg, params, arrays, n_steps)
    if device:
        return outs, summary, final
    out = {k: np.asarray(v) for k, v in outs._asdict().items()}
    out["summary"] = {k: np.asarray(v) for k, v in summary._asdict().items()}
    return out


def default_sigint() -> None:
    """``preexec_fn`` of a child that a test interrupts with SIGINT: the handler back at its default.

    A shell starts background jobs (``cmd &``, ``nohup``) with SIGINT ignored, the children inherit
    that, and Python then installs no KeyboardInterrupt handler, so a test sending SIGINT would
    see nothing happen. Restoring the default before ``exec`` makes the child behave as under a
    terminal, wherever the suite itself was started.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def tiny_scenario(*, name: str | None = "tiny", mode: str = "none", attack: str = "additive",
                  record_every: int | None = None, duration: float = 1.0) -> str:
    """The tiny scenario file the sweep, figure and report tests share (TOML text): a ``duration``
    (1 s) run, one ``attack`` on agent 1 over [0.3, 0.8] s (bias [1, 1]; a hybrid also delta 2),
    metrics window [0.3, duration]."""
    lines = ["[scenario]"] + ([f'name = "{name}"'] if name else []) + [f"duration = {duration!r}", f'mode = "{mode}"']
    if record_every is not None:
        lines.append(f"record_every = {record_every}")
    lines += ["[[attack]]", "agent = 1", f'kind = "{attack}"', "t_start = 0.3", "t_end = 0.8"]
    if attack == "hybrid":
        lines.append("delta = 2.0")
    lines += ["bias = [1.0, 1.0]", "[metrics]", f"window = [0.3, {duration!r}]"]
    return "\n".join(lines) + "\n"
