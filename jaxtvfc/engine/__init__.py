"""The engine: how a batch of scenarios runs (STYLE A1, C12, H42).

Everything below the engine describes one scenario (:func:`jaxtvfc.simulate_one`); this package
is the one place scenarios are batched. Its public surface:

* :func:`run` ``(cfg, params, key, *, vary, batch, noise, engine, chunks, record)``: summaries
  (and on request trajectories) of B scenarios sharing one Config, with the options
  :class:`Engine` (kernel kind, shared numbers baked in, scan unroll, the twin's skip before the
  first onset), :class:`Chunks` (chunk size, devices) and :class:`Record` (trajectory decimation,
  horizon), and the noise mode (:data:`NOISE_MODES`, or its :class:`NoiseMode` object:
  :class:`CommonNoise`, :class:`IndependentNoise`, :class:`HashNoise`; :func:`as_noise` from a
  name); :func:`run_batch` the
  Monte Carlo convenience over it (independent noise, one key per variant).
* batched Params: :func:`stack_params`, :func:`broadcast_params`, :func:`batch_size`,
  :func:`take`, :func:`seed_keys`; :func:`unpaired_rbar` (Rbar_s^exp against the attack-free run
  of another seed: the paper's two-flight reading, host side).
* the engine choice: :func:`choose_engine`, :data:`ENGINES`, :data:`ENGINE_ENV`,
  :data:`SOA_MIN_WORK`, :data:`SOA_MAX_ELEMENT_OPS`, :func:`step_element_ops`, :func:`swarm_lanes`
  (variants per compiled ``swarm`` call); sharding:
  :data:`SHARD_MIN_BATCH`; :func:`cache_size` (compiled kernels, for no-recompile checks);
  the errors :class:`EngineError` and :class:`UnsupportedPrimitiveError`.

Its rooms (private): ``_batched`` (batched Params, ``vary`` and the kernels' layout), ``_lanes``
(lane counts and padding), ``_noise`` (the noise modes and a chunk's draws: threefry written out,
the counter hash), ``_twin`` (twin groups, the twin's skip before the onset, one chunk's host-side
inputs), ``_spec`` (the kernel description, the kernels' one static argument), ``_kernels`` (the
``soa`` and ``vmap`` chunk kernels), ``_shard`` (sharding over devices), ``_choice`` (which
kernel), ``_options`` (the option objects), ``_run`` (the entry), ``_soa`` (the scalarizing
interpreter and its element API).
"""

from jaxtvfc.engine._batched import (
    batch_size as batch_size,
    broadcast_params as broadcast_params,
    seed_keys as seed_keys,
    stack_params as stack_params,
    take as take,
)
from jaxtvfc.engine._choice import (
    ENGINE_ENV as ENGINE_ENV,
    SOA_MAX_ELEMENT_OPS as SOA_MAX_ELEMENT_OPS,
    SOA_MIN_WORK as SOA_MIN_WORK,
    choose_engine as choose_engine,
    step_element_ops as step_element_ops,
    swarm_lanes as swarm_lanes,
)
from jaxtvfc.engine._kernels import cache_size as cache_size
from jaxtvfc.engine._noise import (
    NOISE_MODES as NOISE_MODES,
    CommonNoise as CommonNoise,
    HashNoise as HashNoise,
    IndependentNoise as IndependentNoise,
    NoiseMode as NoiseMode,
    as_noise as as_noise,
)
from jaxtvfc.engine._options import (
    ENGINES as ENGINES,
    Chunks as Chunks,
    Engine as Engine,
    EngineError as EngineError,
    Record as Record,
)
from jaxtvfc.engine._run import run as run, run_batch as run_batch
from jaxtvfc.engine._shard import SHARD_MIN_BATCH as SHARD_MIN_BATCH
from jaxtvfc.engine._soa import UnsupportedPrimitiveError as UnsupportedPrimitiveError
from jaxtvfc.engine._twin import unpaired_rbar as unpaired_rbar

__all__ = [
    "ENGINES", "ENGINE_ENV", "NOISE_MODES", "SHARD_MIN_BATCH", "SOA_MAX_ELEMENT_OPS", "SOA_MIN_WORK", "Chunks",
    "CommonNoise", "Engine", "EngineError", "HashNoise", "IndependentNoise", "NoiseMode", "Record",
    "UnsupportedPrimitiveError", "as_noise", "batch_size", "broadcast_params", "cache_size",
    "choose_engine", "run", "run_batch", "seed_keys", "stack_params", "step_element_ops", "swarm_lanes", "take",
    "unpaired_rbar",
]
