"""The engine: how a batch of scenarios runs (STYLE A1, C12, H42).

Everything below the engine describes one scenario (:func:`jaxtvfc.simulate_one`); this package
is the one place scenarios are batched.

* :mod:`jaxtvfc.engine.batch`: batched Params (:func:`~jaxtvfc.engine.batch.stack_params`,
  :func:`~jaxtvfc.engine.batch.broadcast_params`), :func:`~jaxtvfc.engine.batch.run_batch`
  (trajectories or summaries) and the fast summary kernel
  :func:`~jaxtvfc.engine.batch.run_batch_fast` (scalarized or ``vmap``, twin groups, lanes,
  sharding over host devices).
* :mod:`jaxtvfc.engine._soa`: the scalarizing interpreter behind the ``"soa"`` engine.
"""

from jaxtvfc.engine import batch as batch

__all__ = ["batch"]
