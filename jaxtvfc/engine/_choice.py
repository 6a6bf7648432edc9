"""Which kernel runs a Config: the scalarized ``soa`` engine, the row-block ``swarm`` engine or
``vmap`` (by size and work)."""

from __future__ import annotations

import functools
import os
from typing import Optional

import jax
import jax.numpy as jnp
import jax.random as jr

from jaxtvfc._simulate import attacked_step, init_sim
from jaxtvfc.config import Config
import jaxtvfc.engine._soa as _soa
import jaxtvfc.kinds as kinds
from jaxtvfc.engine._options import ENGINES, EngineError
from jaxtvfc.noise import draw_noise

__all__ = ["ENGINES", "ENGINE_ENV", "SOA_MAX_ELEMENT_OPS", "SOA_MIN_WORK", "SWARM_MAX_LANES", "SWARM_MAX_ROW_LANES",
           "SWARM_MIN_AGENTS", "choose_engine", "step_element_ops", "swarm_lanes"]

SOA_MAX_ELEMENT_OPS = 12_000
"""Above this many element operations per step, :func:`choose_engine` picks ``vmap``: the
scalarized program's compile time grows linearly with it (``docs/bench.md``)."""

SOA_MIN_WORK = 2e7
"""Below this many agent-steps in one call, :func:`choose_engine` picks ``vmap``. The scalarized
kernel compiles in ~6 s at N = 6 against ~4 s for ``vmap`` and runs ~9x faster on one device
(1.54e7 vs 1.75e6 agent-steps/s, ``docs/bench.md``), so it pays off from a few million
agent-steps; the threshold is kept conservative (e.g. 56 variants of a 60 s run at N = 6) so that
short runs, and the test suite, keep the quicker compile."""

SWARM_MIN_AGENTS = 13
"""From this many agents on (where the unrolled ``soa`` step exceeds :data:`SOA_MAX_ELEMENT_OPS`:
9,781 element operations at N = 12, 20,137 at N = 24), :func:`choose_engine` picks ``swarm``
rather than ``vmap`` for a call of at least :data:`SOA_MIN_WORK` agent-steps (the measurement is
in :func:`choose_engine`'s docstring)."""

SWARM_MAX_LANES = 512
"""At most this many variants per compiled call of the ``swarm`` kernel (:func:`swarm_lanes`)."""

SWARM_MAX_ROW_LANES = 512_000
"""At most this many agents x variants per compiled call of the ``swarm`` kernel (:func:`swarm_lanes`)."""

ENGINE_ENV = "JAXTVFC_ENGINE"
"""Environment variable forcing the engine of :func:`choose_engine` (one of :data:`ENGINES`)."""


@functools.lru_cache(maxsize=64)
def step_element_ops(cfg: Config) -> int:
    """Element operations of one attacked step of ``cfg`` once unrolled (:func:`_soa.element_count`)."""
    from jaxtvfc.defaults import default_params

    p = default_params(cfg)
    st = jax.eval_shape(lambda: init_sim(cfg, p))  # shapes only: no small program compiled per op
    z = jax.eval_shape(lambda: draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p.x0.dtype))
    return _soa.element_count(
        lambda pp, s, zz: attacked_step(cfg, pp, s.system, s.metrics, s.step, zz, 1.0), p, st, z)


@functools.lru_cache(maxsize=64)
def plugin_unhandled(cfg: Config) -> frozenset:
    """The primitives of ``cfg``'s attacked step the ``soa`` engine cannot scalarize (checked for
    Configs with plug-in kinds only: the built-ins are covered by construction, ``tests/test_soa.py``)."""
    from jaxtvfc.defaults import default_params

    p = default_params(cfg)
    st = jax.eval_shape(lambda: init_sim(cfg, p))  # shapes only: no small program compiled per op
    z = jax.eval_shape(lambda: draw_noise(cfg, jr.key(0), jnp.zeros((), jnp.int32), p.x0.dtype))
    return _soa.unhandled(lambda pp, s, zz: attacked_step(cfg, pp, s.system, s.metrics, s.step, zz, 1.0), p, st, z)


def engine_for(cfg: Config, kind: str) -> str:
    """``kind``, except that a Config with plug-in kinds whose primitives ``soa`` does not cover
    runs on ``vmap`` (said once, :class:`jaxtvfc.extend.PluginFallbackWarning`)."""
    if kind != "soa" or not kinds.uses_plugins(cfg):
        return kind
    missing = plugin_unhandled(cfg)
    if not missing:
        return kind
    from jaxtvfc.extend import warn_fallback

    warn_fallback(cfg, missing)
    return "vmap"


def swarm_lanes(cfg: Config) -> int:
    """Variants per compiled call of the ``swarm`` kernel: :data:`SWARM_MAX_LANES`, fewer from
    :data:`SWARM_MAX_ROW_LANES` / N on (at least 8). Each element is an ``(N, lanes)`` block, and
    a step streams a few hundred of them: measured (float64, the headline workload, common noise,
    one process, load average 26 on the shared 2-core EPYC), N = 96: 3.63e6 agent-steps/s with 512
    variants per call against 1.91e6 with 4,096; N = 1,000: 1.86e6 with 512 against 1.30e6 with 64."""
    return int(max(8, min(SWARM_MAX_LANES, SWARM_MAX_ROW_LANES // max(cfg.n_agents, 1))))


def choose_engine(cfg: Config, work: Optional[float] = None) -> str:
    """The engine for ``cfg``: ``"soa"`` unless the unrolled step would exceed
    :data:`SOA_MAX_ELEMENT_OPS`; above it ``"swarm"`` (from :data:`SWARM_MIN_AGENTS` agents);
    ``"vmap"`` when the call's ``work`` (agent-steps) is below :data:`SOA_MIN_WORK` (the compile
    would cost more than it saves). ``$JAXTVFC_ENGINE`` forces one.

    The ``swarm`` rule is measured (float64; the bench's headline group ``cl_gain`` of the shipped
    ``strength_x_gain`` grid with ``scenario.n_agents`` set, a ring with chords, common noise,
    shared numbers baked; one process, the kinds one after the other, each timed on its second
    call; a 2-core AMD EPYC shared with other jobs, load average 20-29, so single runs, +-2x):

    ======  ======  ===================  =========  =============
    N       engine  variants (per call)  compile s  agent-steps/s
    ======  ======  ===================  =========  =============
    6       soa     4,096                59.4       2.37e6
    24      swarm   4,096 (512)          54.6       2.43e6
    24      vmap    4,096                37.6       6.90e5
    96      swarm   4,096 (512)          60.0       1.79e6
    96      vmap    4,096                46.6       6.55e5
    1,000   swarm   512                  56.9       1.30e6
    1,000   vmap    512                  39.9       4.50e5
    10,000  swarm   512 (51)             132        4.37e5
    10,000  vmap    64                   91.1       2.76e5
    ======  ======  ===================  =========  =============

    Raises:
        EngineError: ``$JAXTVFC_ENGINE`` is not one of :data:`ENGINES`.
    """
    forced = os.environ.get(ENGINE_ENV)
    if forced:
        if forced not in ENGINES:
            raise EngineError(f"{ENGINE_ENV} must be one of {', '.join(ENGINES)}, got {forced!r}")
        return engine_for(cfg, forced)
    if work is not None and work < SOA_MIN_WORK:
        return "vmap"
    if step_element_ops(cfg) > SOA_MAX_ELEMENT_OPS:
        return "swarm" if cfg.n_agents >= SWARM_MIN_AGENTS else "vmap"
    return engine_for(cfg, "soa")
