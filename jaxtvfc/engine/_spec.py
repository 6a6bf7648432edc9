"""The kernel description: everything static about one compiled chunk, in one hashable object.

A chunk kernel (:mod:`jaxtvfc.engine._kernels`) is compiled once per :class:`Kernel`: its single
static argument, so the kernels' jit caches (and the sharded kernels', :mod:`jaxtvfc.engine._shard`)
are keyed by one value whose fields say what changes the program. Every field is a Python value
(the Config, ints, bools, tuples, a :class:`~jaxtvfc.engine._noise.NoiseMode`, the baked shared
leaves :class:`~jaxtvfc.engine._twin.Fixed`), never an array: a new number is a new Params value,
not a new kernel.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from jaxtvfc import metrics
from jaxtvfc.config import Config, Params
from jaxtvfc.engine._noise import NoiseMode
from jaxtvfc.engine._options import ENGINES

__all__ = ["Kernel", "finalize_metrics", "init_metrics", "metrics_step"]

LAYOUTS = ("first", "last")


@dataclasses.dataclass(frozen=True)
class Kernel:
    """The static description of one chunk kernel.

    Attributes:
        cfg: the shared static structure.
        kind: ``"soa"`` (scalarized) or ``"vmap"``.
        batch: the variants (lanes) one call runs, padding included.
        groups: the attack-free twin's groups (``batch`` when the twin is per variant).
        gather: the twin's index reaches the variants through ``gidx`` (grouped twin) rather than
            lane by lane (twin per variant).
        batched: per Params field, whether it varies across the chunk (batch-last) or is shared.
        twin_batched: the same for the twin's Params.
        noise: the noise mode (its rules: keys per variant or shared, the draws).
        draw: per noise channel, whether the chunk draws it (:meth:`NoiseMode.drawn`).
        n_steps: the steps summarized.
        unroll: the time scan's unroll factor.
        layout: the ``vmap`` kernel's carried batch axis, ``"first"`` or ``"last"``.
        fixed: the shared leaves baked in as constants (``soa``), or None (traced).
        twin_skip: run the twin only from the chunk's first attack onset on (phase 1 runs the
            attacked lanes alone; :func:`jaxtvfc.engine._twin.twin_skip_exact` says when this is exact).
        metric_groups: which summary groups the metrics compute (None: every group).
    """

    cfg: Config
    kind: str
    batch: int
    groups: int
    gather: bool
    batched: tuple
    twin_batched: tuple
    noise: NoiseMode
    draw: tuple
    n_steps: int
    unroll: int = 1
    layout: str = "first"
    fixed: Optional[object] = None
    twin_skip: bool = False
    metric_groups: Optional[tuple] = None

    def __post_init__(self):
        if self.kind not in ENGINES:
            raise ValueError(f"Kernel.kind: one of {', '.join(ENGINES)}, got {self.kind!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"Kernel.layout: one of {', '.join(LAYOUTS)}, got {self.layout!r}")

    @property
    def twin_on(self) -> bool:
        """Whether the attack-free twin runs (``Config.reference_twin``)."""
        return bool(self.cfg.reference_twin)

    @property
    def freeze(self) -> bool:
        """Whether the closed loops freeze at their last finite state once diverged: only when a
        selected metric group reads the state after a divergence (:func:`jaxtvfc.metrics.needs_freeze`)."""
        return metrics.needs_freeze(self.metric_groups)

    @property
    def twin_per_variant(self) -> bool:
        """Whether the twin is one per variant (the noise differs per variant)."""
        return self.noise.batched(self.cfg)

    def per_device(self, n_devices: int) -> Kernel:
        """The description of one device's shard of this chunk (``batch / n_devices`` variants;
        the twin's groups split with them when it is per variant, else replicated)."""
        per = self.batch // n_devices
        return dataclasses.replace(self, batch=per, groups=per if self.twin_per_variant else self.groups)


# --- the metrics the kernels compute (every kernel's call of jaxtvfc.metrics is here) -------------

def init_metrics(spec: Kernel, p: Params):
    """The running summaries at t = 0 (one scenario) of the groups ``spec`` asks for."""
    return metrics.init_metrics(spec.cfg, p, spec.metric_groups)


def metrics_step(spec: Kernel, p: Params, m, k, index, index_ref, alarm, active, diverged, err):
    """One step of the running summaries (one scenario): the attacked index, the twin's."""
    return metrics.metrics_step(spec.cfg, p, m, k, index, index_ref, alarm, active, diverged, err, spec.metric_groups)


def finalize_metrics(spec: Kernel, p: Params, m):
    """The :class:`~jaxtvfc.metrics.Summary` of the running summaries after ``spec.n_steps`` steps."""
    return metrics.finalize(spec.cfg, p, m, spec.n_steps, spec.metric_groups)
