"""The parsed sweep spec as data: :class:`Axis`, :class:`RandomAxis`, :class:`SweepSpec`.

Parsing and checking are :mod:`jaxtvfc.sweep.spec`; the variants built from a spec are
:mod:`jaxtvfc.sweep.variants`. Both import these types from here (so neither imports the other's
module to name them).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any, Optional

__all__ = ["Axis", "RandomAxis", "SweepSpec"]


@dataclasses.dataclass(frozen=True)
class Axis:
    """One axis of the variant product.

    Attributes:
        kind: ``"grid"`` or ``"zip"`` (or ``"random"``, see :class:`RandomAxis`).
        keys: the scenario keys it sets.
        points: one tuple of values (one per key) per point.
        field: its place in the spec (``sweep.grid[0]``), for messages.
        scale: ``"linear"``, ``"log"`` (a ``logspace`` axis) or ``"category"``.
    """

    kind: str
    keys: tuple[str, ...]
    points: tuple[tuple[Any, ...], ...]
    field: str
    scale: str = "linear"


@dataclasses.dataclass(frozen=True)
class RandomAxis(Axis):
    """``[sweep.random]``: n points drawn from per-key distributions (seeded by the spec's seed)."""

    dists: tuple[tuple[str, str, tuple], ...] = ()


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed, checked sweep spec.

    Attributes:
        name: the sweep's name (default: the file's stem).
        description: free text.
        base: the base scenario document (parsed TOML), before ``set``.
        base_path: where it came from (``None`` for an inline ``[base]``).
        seeds: Monte Carlo noise draws per variant.
        seed: master seed.
        noise: one of :data:`jaxtvfc.noise.NOISE_MODES` (``"common"``, ``"independent"``, ``"hash"``).
        metrics: metric names to keep.
        set: fixed overrides ``key -> value``.
        axes: grid axes, then zip axes, then the random axis (row-major variant order).
        text: the spec file's text as given (hashed for resume).
    """

    name: str
    description: str
    base: dict
    base_path: Optional[Path]
    seeds: int
    seed: int
    noise: str
    metrics: tuple[str, ...]
    set: dict
    axes: tuple[Axis, ...]
    text: str = ""

    @property
    def keys(self) -> tuple[str, ...]:
        """Every swept key, in axis order."""
        return tuple(k for a in self.axes for k in a.keys)

    @property
    def n_variants(self) -> int:
        """Number of variants (product of the axis lengths)."""
        return math.prod(len(a.points) for a in self.axes) if self.axes else 1

    def resolved(self) -> dict:
        """The spec with every default filled in (``resolved.toml``), JSON/TOML-ready."""
        out: dict[str, Any] = dict(
            name=self.name, description=self.description, seeds=self.seeds, seed=self.seed,
            noise=self.noise, metrics=list(self.metrics), set=dict(self.set),
            grid=[], zip=[],
        )
        if self.base_path is not None:
            out["base"] = str(self.base_path)
        for a in self.axes:
            if isinstance(a, RandomAxis):
                out["random"] = {"n": len(a.points), **{k: {d: list(args)} for k, d, args in a.dists}}
            elif a.kind == "grid":
                out["grid"].append({"key": a.keys[0], "values": [p[0] for p in a.points]})
            else:
                out["zip"].append({"keys": list(a.keys), "values": [list(p) for p in a.points]})
        return {"sweep": out, "base": self.base}

    def digest(self) -> str:
        """A hash of what determines the results (the resolved spec and the base scenario).

        The base file's *path* is left out (its content is in): the same spec run from another
        working directory, or through another relative path, has the same hash.
        """
        doc = self.resolved()
        doc["sweep"].pop("base", None)
        blob = json.dumps(_jsonable(doc), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    isoformat = getattr(x, "isoformat", None)  # TOML dates and times
    return isoformat() if callable(isoformat) else x
