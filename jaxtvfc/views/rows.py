"""Row filters and row order of a sweep's table (``--where`` and ``--by`` of ``table``, ``heatmap``,
``plot line``; host side).

A filter is ``KEY OP VALUE`` with ``OP`` one of ``= != <= >= < >`` (``==`` is ``=``); ``VALUE`` is
read as TOML where it parses (``0.5``, ``"cl"``, ``true``, ``[1, 1]``), else as the bare text
(``scenario.mode=none``). Numbers match with a relative tolerance of 1e-6; a filter that keeps
no row is an error listing the key's values (to 6 digits, enough to select one of a logspace
axis). List-valued keys (stored as their TOML text, e.g. ``"[1, 1]"``) compare as vectors of
numbers (``[-1,-1]`` matches ``[-1.0, -1.0]``, element-wise to 1e-6); their components and norm are
columns too (:func:`with_columns`: ``attack[0].bias[0]``, ``|attack[0].bias|``). Several filters all
apply (AND).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Optional

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Where", "as_vector", "fmt_value", "derived_columns", "order_by", "parse_where", "select", "describe", "with_columns"]

_OPS = ("!=", "<=", ">=", "==", "=", "<", ">")
_RTOL = 1e-6


class Where(tuple):
    """One filter ``(key, op, value, text)``."""

    __slots__ = ()

    @property
    def key(self) -> str:
        """The column."""
        return self[0]

    @property
    def op(self) -> str:
        """The operator (``=`` for ``==``)."""
        return self[1]

    @property
    def value(self) -> Any:
        """The parsed value."""
        return self[2]

    @property
    def text(self) -> str:
        """The filter as written."""
        return self[3]


def _value(raw: str) -> Any:
    from jaxtvfc.sweep.keys import parse_value

    return parse_value(raw)


def parse_where(texts: Optional[Sequence[str]]) -> list[Where]:
    """Parse ``--where`` filters.

    Raises:
        SweepError: (field ``--where``) a filter without an operator or key.
    """
    from jaxtvfc.errors import SweepError

    out = []
    for text in texts or ():
        m = re.match(r"^\s*([^=!<>]+?)\s*(!=|<=|>=|==|=|<|>)\s*(.*)$", text)
        if not m or not m.group(1) or m.group(3) == "":
            raise SweepError("--where", f"expected KEY=VALUE (or KEY!=, <, <=, >, >= VALUE), got {text!r}")
        op = "=" if m.group(2) == "==" else m.group(2)
        out.append(Where((m.group(1), op, _value(m.group(3)), text.strip())))
    return out


def _norm_text(v) -> str:
    return re.sub(r"\s+", "", str(v))


def fmt_value(v) -> str:
    """A swept value for a tick, legend or title: numbers to 4 significant digits
    (``1.9999999999999998`` -> ``2``), lists element-wise (``[0.5, 0.5]``), text as it is."""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v)).lower()
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.4g}"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(fmt_value(x) for x in v) + "]"
    text = str(v)
    if text.startswith("[") and text.endswith("]"):
        vec = as_vector(text)
        if vec is not None:
            return fmt_value(list(vec))
    return text


def as_vector(v) -> Optional[tuple]:
    """A list value (a list, or its TOML text ``"[1, 1.5]"``) as a tuple of floats; None if not one."""
    import tomllib

    if isinstance(v, (list, tuple, np.ndarray)):
        items = list(v)
    elif isinstance(v, str) and v.strip().startswith("["):
        try:
            items = tomllib.loads(f"v = {v.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            return None
    else:
        return None
    try:
        return tuple(float(x) for x in items)
    except (TypeError, ValueError):
        return None


def _vector_column(col) -> Optional[list]:
    """The column's values as vectors (every value a list of numbers of one length), else None."""
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    if is_numeric_dtype(col) or is_bool_dtype(col) or len(col) == 0:
        return None
    vecs = [as_vector(v) for v in col.tolist()]
    if any(v is None for v in vecs) or len({len(v) for v in vecs}) != 1:  # type: ignore[arg-type]
        return None
    return vecs


_COMPONENT = re.compile(r"^(.+)\[(\d+)\]$")
_NORM = re.compile(r"^\|(.+)\|$")


def derived_columns(table) -> list[str]:
    """The numeric columns :func:`with_columns` offers for the table's list-valued keys: each
    component ``KEY[i]`` and the norm ``|KEY|``."""
    out = []
    for c in table.columns:
        vecs = _vector_column(table[c])
        if vecs is not None:
            out += [f"{c}[{i}]" for i in range(len(vecs[0]))] + [f"|{c}|"]
    return out


def with_columns(table, names) -> Any:
    """``table`` with the derived numeric columns among ``names`` added (a copy where one is
    added): ``KEY[i]`` (component i of the list-valued key KEY) and ``|KEY|`` (its Euclidean
    norm). Names that are columns already, or not derived ones, are left alone."""
    extra = {}
    for name in names:
        if name is None or name in table.columns or name in extra:
            continue
        m, n = _COMPONENT.match(name), _NORM.match(name)
        base = m.group(1) if m else (n.group(1) if n else None)
        if base is None or base not in table.columns:
            continue
        vecs = _vector_column(table[base])
        if vecs is None:
            continue
        arr = np.asarray(vecs, float)
        if m:
            i = int(m.group(2))
            if i >= arr.shape[1]:
                continue
            extra[name] = arr[:, i]
        else:
            extra[name] = np.linalg.norm(arr, axis=1)
    if not extra:
        return table
    return table.assign(**extra)


def _mask(col, w: Where):
    import pandas as pd
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    from jaxtvfc.errors import SweepError

    v = w.value
    if is_bool_dtype(col):
        if not isinstance(v, bool):
            v = str(v).lower() in ("true", "1", "yes")
        if w.op not in ("=", "!="):
            raise SweepError("--where", f"{w.text!r}: {w.key} is true/false; use = or !=")
        eq = col.astype(bool) == v
        return eq if w.op == "=" else ~eq
    if is_numeric_dtype(col) and not (isinstance(v, (int, float)) and not isinstance(v, bool)):
        raise SweepError("--where", f"{w.text!r}: the value {w.value!r} is not a number, and {w.key} is numeric "
                         f"(values {_values_text(col)})")
    if is_numeric_dtype(col):
        x = col.astype(float).to_numpy()
        close = np.isclose(x, float(v), rtol=_RTOL, atol=0.0) | (x == float(v))
        res = {"=": close, "!=": ~close, "<": (x < v) & ~close, ">": (x > v) & ~close,
               "<=": (x <= v) | close, ">=": (x >= v) | close}[w.op]
        return pd.Series(res, index=col.index)
    if w.op not in ("=", "!="):
        raise SweepError("--where", f"{w.text!r}: {w.key} is not numeric; use = or != (or a component "
                         f"{w.key}[0] or the norm |{w.key}| of a list-valued key)")
    vecs = _vector_column(col)
    target_vec = as_vector(v)
    if vecs is not None and target_vec is not None:
        a = np.asarray(vecs, float)
        b = np.asarray(target_vec, float)
        if a.shape[1] != b.size:
            eq = pd.Series(False, index=col.index)
        else:
            close = np.isclose(a, b[None, :], rtol=_RTOL, atol=0.0) | (a == b[None, :])
            eq = pd.Series(close.all(axis=1), index=col.index)
        return eq if w.op == "=" else ~eq
    target = _norm_text(v if not isinstance(v, list) else "[" + ", ".join(map(str, v)) + "]")
    eq = col.map(_norm_text) == target
    return eq if w.op == "=" else ~eq


def _values_text(col, limit: int = 12) -> str:
    vals = list(dict.fromkeys(col.tolist()))
    shown = ", ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in vals[:limit])
    return shown + (f", ... ({len(vals)} values)" if len(vals) > limit else "")


def select(table, where: Sequence[Where] | Sequence[str] | None):
    """The rows of ``table`` that pass every filter (a copy; the index is reset).

    Raises:
        SweepError: (field ``--where``) an unknown key, or a filter that keeps no row (the message
            lists the key's values).
    """
    from jaxtvfc.errors import SweepError

    filters = [w if isinstance(w, Where) else parse_where([w])[0] for w in (where or ())]
    df = with_columns(table, [w.key for w in filters])
    for w in filters:
        if w.key not in df.columns:
            derived = derived_columns(df)
            raise SweepError("--where", f"{w.text!r}: {w.key!r} is not a column of the table; columns: "
                             f"{', '.join(map(str, df.columns))}"
                             + (f"; derived: {', '.join(derived)}" if derived else ""))
        kept = df[_mask(df[w.key], w).to_numpy()]
        if kept.empty:
            raise SweepError("--where", f"{w.text!r} keeps no row; {w.key} takes the values "
                             f"{_values_text(df[w.key])}")
        df = kept
    return df.reset_index(drop=True)


def describe(where: Sequence[Where] | Sequence[str] | None) -> str:
    """``"where a = 1, b != x"`` for a title (``""`` without filters)."""
    filters = [w if isinstance(w, Where) else parse_where([w])[0] for w in (where or ())]
    if not filters:
        return ""
    return "where " + ", ".join(f"{w.key} {w.op} {fmt_value(w.value)}" for w in filters)


def order_by(agg: pd.DataFrame, by: Sequence[str], reference=None) -> pd.DataFrame:
    """Rows of an aggregate sorted by the ``by`` keys in the order given (the first key varies
    slowest); each key's values in their order in ``reference`` (default ``agg``): numbers
    ascending, other values in order of first appearance (the spec's axis order)."""
    import pandas as pd

    if not by:
        return agg
    ref = agg if reference is None else reference
    keys = []
    for k in by:
        vals = list(dict.fromkeys(ref[k].tolist()))
        numeric = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                      for v in vals)
        vecs = [as_vector(v) for v in vals]
        if numeric:
            order = sorted(vals)
        elif vals and all(v is not None for v in vecs):
            order = [v for _, v in sorted(zip(vecs, vals), key=lambda p: p[0])]  # pyright: ignore[reportCallIssue, reportArgumentType]  (vectors: element-wise)
        else:
            order = vals
        rank = {v: i for i, v in enumerate(order)}
        keys.append(pd.Series([rank.get(v, len(order)) for v in agg[k].tolist()], index=agg.index))
    frame = pd.concat(keys, axis=1, keys=range(len(keys)))
    idx = frame.sort_values(list(range(len(keys))), kind="stable").index
    return agg.loc[idx].reset_index(drop=True)
