"""The options of :func:`jaxtvfc.engine.run`: small frozen objects, checked when built.

Modelled on diffrax's ``SaveAt``: each groups the arguments of one concern, so a call reads
``run(cfg, params, key, noise="common", engine=Engine("soa", bake_shared=True),
chunks=Chunks(4096), record=Record(every=10))``. A plain string for ``engine`` and a plain int
for ``chunks`` are the common shorthands.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Sequence
from typing import Any, Optional, Union

from jaxtvfc.errors import JaxtvfcError

__all__ = ["Chunks", "ENGINES", "Engine", "EngineError", "Record", "as_chunks", "as_engine"]

ENGINES = ("soa", "swarm", "vmap")
"""The chunk kernels: ``soa`` (scalarized, :mod:`jaxtvfc.engine._soa`), ``swarm`` (the agent axis kept as
rows, :mod:`jaxtvfc.engine._swarm`) and ``vmap``."""


class EngineError(JaxtvfcError, ValueError):
    """A call of the engine is malformed (an option, a key, ``vary``, ``$JAXTVFC_ENGINE``); the
    message names the offending argument and what is allowed."""


def _int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise EngineError(f"{name}: an integer >= {low}, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class Engine:
    """How a chunk's steps are evaluated.

    Attributes:
        kind: ``"soa"`` (scalarized, :mod:`jaxtvfc.engine._soa`), ``"vmap"``, or None:
            :func:`~jaxtvfc.engine.choose_engine` by the size of the unrolled step and the
            call's work (``$JAXTVFC_ENGINE`` forces one).
        bake_shared: with ``soa``, compile the Params leaves shared by the whole batch into the
            kernel as constants: every branch on them alone (the resilience mode, switched-off
            realism, zero noise channels) is resolved while tracing. Faster, but other shared
            values compile another kernel (the sweep layer bakes: a group's shared numbers are
            the same in every chunk).
        unroll: the time scan's unroll factor.
        twin_skip: with noise per variant (one attack-free twin per variant), run the twin only
            from the chunk's first attack onset on, where that is exact (the same numbers bit for
            bit: built-in kinds, shared leaves traced, :func:`jaxtvfc.engine._twin.twin_skip_exact`;
            False: the twin from step 0, for comparisons).
    """

    kind: Optional[str] = None
    bake_shared: bool = False
    unroll: int = 1
    twin_skip: bool = True

    def __post_init__(self):
        if self.kind is not None and self.kind not in ENGINES:
            raise EngineError(f"engine: one of {', '.join(ENGINES)} (or None to choose), got {self.kind!r}")
        if not isinstance(self.bake_shared, bool):
            raise EngineError(f"engine.bake_shared: True or False, got {self.bake_shared!r}")
        object.__setattr__(self, "unroll", _int("engine.unroll", self.unroll, 1))
        if not isinstance(self.twin_skip, bool):
            raise EngineError(f"engine.twin_skip: True or False, got {self.twin_skip!r}")


@dataclasses.dataclass(frozen=True)
class Chunks:
    """How a batch is cut into compiled calls and placed on devices.

    Attributes:
        size: at most this many variants per compiled call (the memory bound). A batch runs in
            as few calls as this allows, of equal size (:func:`~jaxtvfc.engine._lanes.balanced_chunk`),
            the last one padded so that one compiled kernel serves every call. None: the whole
            batch in one call.
        devices: devices to shard every chunk over (``jax.shard_map`` on a 1-D mesh over the
            batch; same numbers bit for bit). None: every local device when a chunk has at
            least :data:`~jaxtvfc.engine.SHARD_MIN_BATCH` variants and there are several, else
            the first local device.
    """

    size: Optional[int] = None
    devices: Optional[Sequence] = None

    def __post_init__(self):
        if self.size is not None:
            object.__setattr__(self, "size", _int("chunks.size", self.size, 1))
        if self.devices is not None:
            devs = tuple(self.devices)
            if not devs:
                raise EngineError("chunks.devices: give at least one device (or None for the default)")
            object.__setattr__(self, "devices", devs)


@dataclasses.dataclass(frozen=True)
class Record:
    """What a run returns besides the summaries.

    Attributes:
        every: record the trajectory every ``every`` steps (``jit(vmap(simulate_one))``,
            memory O(batch x steps / every)); 0: the summaries only (the fast kernels, memory
            O(chunk)).
        n_steps: summarize the first ``n_steps`` steps instead of ``cfg.n_steps`` (benchmarks;
            summaries only). None: the whole run.
    """

    every: int = 0
    n_steps: Optional[int] = None

    def __post_init__(self):
        object.__setattr__(self, "every", _int("record.every", self.every, 0))
        if self.n_steps is not None:
            object.__setattr__(self, "n_steps", _int("record.n_steps", self.n_steps, 1))
            if self.every:
                raise EngineError("record: n_steps shortens summary runs only (every = 0)")


def as_engine(engine: Union[None, str, Engine]) -> Engine:
    """``None`` / a kind / an :class:`Engine` -> an :class:`Engine`."""
    if isinstance(engine, Engine):
        return engine
    if engine is None or isinstance(engine, str):
        return Engine(engine)
    raise EngineError(f"engine: an Engine, one of {', '.join(ENGINES)}, or None, got {engine!r}")


def as_chunks(chunks: Union[None, int, Chunks]) -> Chunks:
    """``None`` / a chunk size / a :class:`Chunks` -> a :class:`Chunks`."""
    if isinstance(chunks, Chunks):
        return chunks
    if chunks is None:
        return Chunks()
    if isinstance(chunks, numbers.Integral) and not isinstance(chunks, bool):
        return Chunks(int(chunks))
    raise EngineError(f"chunks: a Chunks, a chunk size or None, got {chunks!r}")
