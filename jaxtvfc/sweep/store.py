r"""The run directory of a sweep: nothing lost, nothing mixed (STYLE G38).

``OUT/`` holds

* ``spec.toml``: the spec file as given; ``resolved.toml``: the spec with every default filled in
  (:meth:`~jaxtvfc.sweep.spec.SweepSpec.resolved`, written by :func:`toml_dumps`, ``tomli_w``);
* ``manifest.json`` (:data:`jaxtvfc.io.SWEEP_MANIFEST`): the manifest core of
  :func:`jaxtvfc.io.new_manifest` (precision, versions, git revision, host, start and finish
  times), the spec hash (:meth:`~jaxtvfc.sweep.spec.SweepSpec.digest`), the chunk plan (groups
  and chunks), and one entry per session (start and end times, what it ran, how it ended). Only
  the driver writes it;
* ``chunks/chunk-NNNNNN.parquet``: one file per chunk of results, each written through
  :func:`jaxtvfc.io.atomic_path` (temporary name, fsync, rename), so a file that exists is complete;
* ``table.parquet`` (+ ``table.csv``): the assembled table, written last.

A chunk's content depends only on (spec, chunk index): a rerun lists the finished chunks
(:meth:`RunDir.finished`) and runs the rest; the assembled table is the same bit for bit.
A directory holding another spec (a different hash or precision) is refused, never mixed.
The manifest, the chunk files, that resume rule and the sessions are those of the one
resumable-run session (:mod:`jaxtvfc.sweep.session`); :class:`RunDir` adds the spec files and
the table.

Table columns (:func:`assemble`): ``variant``, ``draw``, ``group``; every swept key as a column
named by its key (list-valued keys as a string label, the value as written in TOML:
``"[0.5, 0.5]"``); then the metrics (:func:`summary_metric_columns`).
"""

from __future__ import annotations

import json
import shutil
from typing import Any, Optional

import numpy as np

from jaxtvfc import io, metrics as _metrics, tables
import jaxtvfc.sweep.session as session

__all__ = [
    "RunDir",
    "assemble",
    "key_column",
    "summary_metric_columns",
    "toml_dumps",
    "value_label",
]

# --- TOML (written by tomli_w; read by tomllib) ------------------------------------------------------


def toml_dumps(doc: dict) -> str:
    """Write a document (nested dicts and lists, as :mod:`tomllib` returns them) as TOML.

    ``tomllib.loads(toml_dumps(d)) == d`` (``tomli_w``; tested on every shipped spec's resolved
    document). Tuples and NumPy scalars are converted to lists and Python numbers first.
    """
    import tomli_w

    return tomli_w.dumps(_plain(doc))


def value_label(v: Any) -> str:
    """A swept list value as one label, its inline TOML/JSON text: ``[0.5, 0.5]``, ``["a", "b"]``.

    For arrays of numbers, strings and booleans the JSON text is the inline TOML text (floats by
    ``repr``, strings with the same escapes).
    """
    return json.dumps(_plain(v), ensure_ascii=False)


def write_parquet(path, df, metadata: Optional[dict] = None) -> None:
    """Atomically write a DataFrame as Parquet (``metadata``: JSON under the key ``jaxtvfc``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    if metadata is not None:
        meta = dict(table.schema.metadata or {})
        meta[b"jaxtvfc"] = json.dumps(metadata, sort_keys=True).encode()
        table = table.replace_schema_metadata(meta)
    with io.atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def read_parquet_metadata(path) -> tuple[int, dict]:
    """``(number of rows, jaxtvfc metadata)`` of a Parquet file (reads the footer only)."""
    import pyarrow.parquet as pq

    f = pq.ParquetFile(path)
    meta = f.schema_arrow.metadata or {}
    raw = meta.get(b"jaxtvfc")
    return f.metadata.num_rows, (json.loads(raw) if raw else {})


# --- the run directory ---------------------------------------------------------------------------------


def _write_item(path, df, metadata: Optional[dict] = None) -> None:
    write_parquet(path, df, metadata)  # looked up at call time (one place to replace, e.g. in tests)


def _read_item_metadata(path) -> tuple[int, dict]:
    return read_parquet_metadata(path)


def _read_parquet(path):
    import pandas as pd

    return pd.read_parquet(path)


PARQUET = session.ItemFormat(".parquet", _write_item, _read_item_metadata, _read_parquet)
"""Items as Parquet tables with the run's metadata: a sweep's and a sensitivity sweep's chunks."""


class RunDir(session.RunDir):
    """``OUT/`` of one sweep or sensitivity sweep (see the module docstring): the run directory of
    :mod:`jaxtvfc.sweep.session` with Parquet chunks, the spec files and the table.

    Args:
        path: the directory.
    """

    OWNED = ("spec.toml", "resolved.toml", io.SWEEP_MANIFEST, "table.parquet", "table.csv", "fd.parquet", "fd.csv")

    def __init__(self, path):
        super().__init__(path, PARQUET, owned=self.OWNED)
        self.table_path = self.path / "table.parquet"

    def read_chunks(self, indices) -> list:
        """The chunk tables, in index order."""
        return self.read_items(indices)

    def write_spec(self, spec, text: str) -> None:
        """``spec.toml`` (as given) and ``resolved.toml`` (every default filled in, the base
        scenario inline: a spec that loads on its own, with the same hash)."""
        io.atomic_write_text(self.path / "spec.toml", text)
        doc: dict = _plain(spec.resolved())
        base = doc["sweep"].pop("base", None)
        head = f"# {spec.name}: resolved sweep spec (spec hash {spec.digest()})\n"
        if base is not None:
            head += f"# base scenario {base}, inlined as [base]\n"
        io.atomic_write_text(self.path / "resolved.toml", head + toml_dumps(doc))

    def write_table(self, table, metadata: dict, csv: bool = False) -> None:
        """``table.parquet`` (with ``metadata``) and, with ``csv``, ``table.csv``, atomically."""
        write_parquet(self.table_path, table, metadata)
        if csv:
            with io.atomic_open(self.path / "table.csv", "w", newline="") as f:
                table.to_csv(f, index=False)

    def remove(self) -> None:  # pragma: no cover - convenience for interactive use
        """Delete the whole directory."""
        shutil.rmtree(self.path)


def _plain(x: Any) -> Any:
    """Tuples -> lists, NumPy scalars -> Python (a document TOML can hold)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


# --- table columns ---------------------------------------------------------------------------------


def key_column(values: list):
    """One swept key's column: numbers stay numbers (ints as int64 unless mixed with floats),
    booleans booleans, strings strings, and list values become their TOML text
    (``[0.5, 0.5]``), so the column is hashable (``groupby``) and survives Parquet and CSV."""
    vals = [list(v) if isinstance(v, tuple) else v for v in values]
    if all(isinstance(v, bool) for v in vals):
        return np.asarray(vals, dtype=bool)
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in vals):
        return np.asarray(vals, dtype=np.int64)
    if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in vals):
        return np.asarray(vals, dtype=np.float64)
    return np.asarray([v if isinstance(v, str) else value_label(v) for v in vals], dtype=object)


ALWAYS = ("recovered", "diverged")
"""Flags every table holds, asked for or not (``jaxtvfc table``'s fractions, the heatmaps' hatching)."""

AGENT_METRICS = ("detection_delay", "detected") + _metrics.PER_WINDOW
"""The per-agent metrics (of :data:`jaxtvfc.tables.SUMMARY_PER_AGENT`) a sweep table holds: a
summary column over the attacked agents and one column per agent (:func:`summary_metric_columns`): the
detection metrics and the resilience family (:data:`jaxtvfc.metrics.PER_WINDOW`)."""
assert set(AGENT_METRICS) <= set(tables.SUMMARY_PER_AGENT) and set(ALWAYS) <= set(tables.SUMMARY_SCALARS)


def summary_metric_columns(summary: dict, attack_on: np.ndarray, metrics: tuple, n_agents_max: int) -> dict:
    """The table's metric columns computed from a chunk's summaries: the columns of B rows from a batched :class:`~jaxtvfc.metrics.Summary` (as a dict
    of NumPy arrays, batch first).

    * scalar metrics (:data:`jaxtvfc.tables.SUMMARY_SCALARS`) as they are, in the order asked;
      ``recovered`` and ``diverged`` always, after them (the fractions of
      ``jaxtvfc table`` and the heatmaps' hatching and contour need them);
    * per-agent metrics (``detected``, ``detection_delay``): one summary column over the attacked
      agents, ``detected`` = every attacked agent was flagged (False when none is attacked),
      ``detection_delay`` = the largest delay among them (the time until all are flagged; NaN
      unless all are); and one column per agent, ``detected[i]`` / ``detection_delay[i]``
      for agents ``i = 1..N`` numbered as in the scenario file (``agent = 1``): False / NaN for
      an agent that is not attacked or not flagged (and for agents beyond a smaller group's N);
    * the resilience family per attack window (``irm``, ``time_below``, ...): one summary column,
      the worst window of the attacked agents (:data:`jaxtvfc.metrics.PER_WINDOW_WORST`; a window
      NaN by the significance gate is left out; NaN when none is attacked or all are NaN), and one
      column per agent ``irm[i]``, NaN for an agent not attacked.

    Args:
        summary: Summary fields as ``(B, ...)`` arrays.
        attack_on: ``(B, N)`` attacked-agent flags.
        metrics: the requested metric names.
        n_agents_max: the largest N of the sweep (every chunk has the same columns).
    """
    B = np.asarray(summary["restoration"]).reshape(-1).shape[0]
    out: dict[str, Any] = {}
    for name in metrics:
        if name in tables.SUMMARY_SCALARS and name not in ALWAYS:
            out[name] = np.asarray(summary[name]).reshape(B)
    for name in ALWAYS:
        out[name] = np.asarray(summary[name]).reshape(B).astype(bool)
    if "detected" in metrics or "detection_delay" in metrics:
        on = np.asarray(attack_on).reshape(B, -1) > 0
        det = np.asarray(summary["detected"]).reshape(B, -1).astype(bool) & on
        delay = np.asarray(summary["detection_delay"]).reshape(B, -1)
        delay = np.where(det, delay, np.nan)
        any_on = on.any(axis=1)
        all_det = any_on & (det | ~on).all(axis=1)
        worst = np.where(on, delay, -np.inf).max(axis=1) if on.shape[1] else np.full(B, -np.inf)
        N = on.shape[1]
        if "detected" in metrics:
            out["detected"] = all_det
        if "detection_delay" in metrics:
            out["detection_delay"] = np.where(all_det, worst, np.nan)
        pad = n_agents_max - N
        if "detected" in metrics:
            d = np.concatenate([det, np.zeros((B, pad), bool)], axis=1)
            for i in range(n_agents_max):
                out[f"detected[{i + 1}]"] = d[:, i]
        if "detection_delay" in metrics:
            d = np.concatenate([delay, np.full((B, pad), np.nan, delay.dtype)], axis=1)
            for i in range(n_agents_max):
                out[f"detection_delay[{i + 1}]"] = d[:, i]
    on = np.asarray(attack_on).reshape(B, -1) > 0
    pad = np.full((B, n_agents_max - on.shape[1]), np.nan)
    for name in metrics:
        if name not in _metrics.PER_WINDOW:
            continue
        v = np.where(on, np.asarray(summary[name], dtype=np.float64).reshape(B, -1), np.nan)
        valid = ~np.isnan(v)
        worst = _metrics.PER_WINDOW_WORST[name]
        fill = np.inf if worst == "min" else -np.inf
        red = getattr(np.where(valid, v, fill), worst)(axis=1) if v.shape[1] else np.full(B, fill)
        out[name] = np.where(valid.any(axis=1), red, np.nan)
        v = np.concatenate([v, pad], axis=1)
        for i in range(n_agents_max):
            out[f"{name}[{i + 1}]"] = v[:, i]
    return out


def assemble(chunk_frames: list, variants, keys: tuple) -> Any:
    """The final table from the chunk tables and the plan's variant table.

    Rows sorted by (``variant``, ``draw``); columns ``variant, draw, group``, the swept keys
    (:func:`key_column`), the plan's per-variant derived columns (``lambda_2`` and ``degree[i]``
    of the attacked agents, where the graph varies), then the metric columns in chunk order.
    """
    import pandas as pd

    rows = pd.concat(chunk_frames, ignore_index=True) if chunk_frames else pd.DataFrame()
    rows = rows.sort_values(["variant", "draw"], kind="stable").reset_index(drop=True)
    v = rows["variant"].to_numpy()
    data: dict[str, Any] = {"variant": v, "draw": rows["draw"].to_numpy(), "group": rows["group"].to_numpy()}
    for key in keys:
        col = key_column(list(variants[key]))
        data[key] = col[v]
    for c in variants.columns:  # per-variant derived columns of the plan (lambda_2, degree[i])
        if c not in data and c not in keys:
            data[c] = np.asarray(variants[c])[v]
    for c in rows.columns:
        if c not in ("variant", "draw", "group"):
            data[c] = rows[c].to_numpy()
    return pd.DataFrame(data)
