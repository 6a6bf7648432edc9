"""One self-contained static HTML page per run directory, a research summary (``jaxtvfc report
RUN_DIR``; host side).

:func:`write_report` reads a run directory of ``jaxtvfc sweep`` / ``jaxtvfc sensitivity SPEC``
(``manifest.json``, ``spec.toml``, ``resolved.toml``, ``table.parquet``), of ``jaxtvfc paper`` or
``jaxtvfc run`` (``run_info.json``, ``metrics.json``, ``REPORT.md``, CSV tables) or of the studies
(``REPORT.md``), and writes ``RUN_DIR/report.html``. The page reads top down as a summary one
sends a colleague:

1. **Headline**: what was run (the kind, the name, the command line), how many runs, the wall
   time, and the key numbers with their intervals: for a sweep, per main metric (the first of
   :data:`MAIN_METRICS` the table has) the mean over every run with its 95 % t interval over the
   draws, and the lowest and highest cell (one row per variant, :func:`sweep_tables.aggregate`);
   yes/no metrics as the fraction of runs with its Wilson interval; for a ``run`` its metrics.
2. **Report**: ``REPORT.md`` rendered as HTML (markdown-it-py where installed, else a small
   built-in converter for headings, paragraphs, lists, tables and code), expanded.
3. **Figures**: every ``*.png`` of the directory and of ``figures/`` in natural order (``fig3``
   before ``fig10``), captioned by the title the figure was saved with (the PNG's ``Title``,
   :func:`jaxtvfc.views.style.tag_png`), else its alt text in ``REPORT.md``, else its name;
   shown at its size in inches (CSS ``in``, at most the page's width). A sweep without figures
   gets default ones, drawn in memory (nothing is written to the run directory): per main metric
   that varies (at most three) a heatmap over the first two swept keys (a panel per value of a
   third key with at most four values), or a line plot over the one swept key.
4. **Summary table**: for a sweep one row per variant, grouped by the swept keys (the first key's
   value once per group), each metric as ``mean [95 % interval]`` with its unit in the head; the
   reader chooses the columns (check boxes, a few lines of inline JavaScript) and cells wrap, so
   the table never scrolls sideways; click a head to sort (``#sort=COLUMN`` / ``#sort=-COLUMN``
   sorts on load; list values sort element-wise). Else the first CSV table of the directory.
5. **Provenance**: the full command line, devices, chunk size, peak memory (where the run
   recorded it), versions, git revision, host, precision, started/finished.
6. **Configuration** last: the spec as given, the resolved configuration, the scenario recorded
   in the manifest; links to the data files.

It refuses what is not a run directory (no ``manifest.json``, ``run_info.json``,
``table.parquet`` or ``REPORT.md``). The page holds no timestamp of its own (the manifest's times
are the run's), so two reports of the same run are the same bytes; links are relative. On load
the script sets ``data-ready="1"`` on ``<body>``, records the figures' bounding boxes and whether
each image decoded in ``data-figure-boxes`` and every table container's overflow
(``scrollWidth - clientWidth``) in ``data-table-overflow`` (JSON), which the browser test reads
back with ``--dump-dom``.
"""

from __future__ import annotations

import io as _io
import json
import re
import shlex
from datetime import datetime
from pathlib import Path
from typing import Optional

from jaxtvfc.views.markup import (CSS, JS, embed_md_images, esc, figure_html, markdown, md_alts, natural,
                                  sort_value, verdicts)

__all__ = ["MAIN_METRICS", "build_html", "write_report"]

MAIN_METRICS = ("restoration", "time_to_recover", "min_index", "recovered", "diverged")
"""The metrics of the headline and the default figures (those the table has, in this order)."""

_DATA_SUFFIXES = (".parquet", ".csv", ".json", ".md", ".toml", ".txt", ".gz")
_MAX_ROWS = 2000
_CSV_COLUMNS = 10  # a CSV table shows its first 10 columns; the reader chooses the others
_MARKERS = ("manifest.json", "run_info.json", "table.parquet", "REPORT.md")


def _read_json(path: Path) -> Optional[dict]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _manifest(run: Path) -> tuple[Optional[dict], str]:
    for name in ("manifest.json", "run_info.json"):
        doc = _read_json(run / name)
        if doc is not None:
            return doc, name
    return None, ""


def _kind(run: Path, manifest: Optional[dict]) -> str:
    m = manifest or {}
    if (run / "table.parquet").exists():
        return "sensitivity sweep" if m.get("sensitivity") else "sweep"
    if m.get("command"):
        return str(m["command"])
    return "results"


def _fmt(v) -> str:
    from jaxtvfc.views.style import fmt_value

    return fmt_value(v)


def _wall_s(m: dict) -> Optional[float]:
    for k in ("wall_s", "wall_time_s"):
        if isinstance(m.get(k), (int, float)):
            return float(m[k])
    sessions = m.get("sessions")
    if isinstance(sessions, list) and sessions:
        total = 0.0
        for s in sessions:
            try:
                total += (datetime.fromisoformat(s["ended"]) - datetime.fromisoformat(s["started"])).total_seconds()
            except (KeyError, TypeError, ValueError):
                return None
        return total
    try:
        return (datetime.fromisoformat(m["finished"]) - datetime.fromisoformat(m["started"])).total_seconds()
    except (KeyError, TypeError, ValueError):
        return None


def _command_line(m: dict) -> str:
    argv = m.get("argv") or m.get("command_line")
    if isinstance(argv, list) and argv:
        return shlex.join(str(a) for a in argv)
    if isinstance(argv, str):
        return argv
    if m.get("command") == "run" and m.get("scenario_file"):
        return shlex.join(["jaxtvfc", "run", str(m["scenario_file"]), *map(str, m.get("overrides") or [])])
    return ""


# --- the sweep's numbers ---------------------------------------------------------------------------


def _plain(label: str) -> str:
    """A figure label without mathtext (``restoration $R_s$ [s]`` -> ``restoration R_s [s]``)."""
    label = re.sub(r"\\(bar|mathrm|rm)\s*", "", label)
    return re.sub(r"[${}]", "", label).replace("\\", "")


def _metric_label(metric: str) -> str:
    from jaxtvfc.views.figure import metric_label as label

    return _plain(label(metric))


def _key_label(key: str) -> str:
    from jaxtvfc.views.figure import key_unit

    u = key_unit(key)
    return f"{key} [{u}]" if u else key


def _sweep(run: Path):
    from jaxtvfc.views import table as sweep_tables

    table, man = sweep_tables.load(run)
    keys = sweep_tables.swept_keys(table, man)
    metrics = [m for m in MAIN_METRICS if m in table.columns]
    if not metrics:  # e.g. a sensitivity sweep: J and its derivatives
        metrics = [m for m in sweep_tables.metric_columns(table) if m in ("J",)] or sweep_tables.metric_columns(table)[:3]
    return table, man, keys, metrics


def _is_yes_no(table, metric: str) -> bool:
    from pandas.api.types import is_bool_dtype

    return bool(is_bool_dtype(table[metric]))


def _interval_text(mean: float, lo: float, hi: float) -> str:
    import math

    if not math.isfinite(mean):
        return "n/a"
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return _fmt(mean)
    return f"{_fmt(mean)} [{_fmt(lo)}, {_fmt(hi)}]"


def _cells(table, keys, metrics, manifest):
    """One row per variant (``by`` = the swept keys): ``(agg, {metric: (mean, lo, hi) columns})``;
    yes/no metrics as the fraction of runs with the Wilson interval over the cell's runs."""
    from jaxtvfc.views import rows as _rows
    from jaxtvfc.views.figure import wilson
    from jaxtvfc.views.table import aggregate

    numeric = [m for m in metrics if not _is_yes_no(table, m)]
    agg = aggregate(table, by=keys, metrics=numeric, manifest=manifest)
    for m in metrics:
        if m in numeric:
            continue
        g = table.groupby(keys, sort=False, dropna=False)[m] if keys else table.assign(_a=0).groupby("_a")[m]
        k, n = g.sum().to_numpy(), g.size().to_numpy()
        lo, hi = wilson(k, n)
        agg[f"{m}_mean"], agg[f"{m}_ci_low"], agg[f"{m}_ci_high"] = k / n, lo, hi
    return _rows.order_by(agg, keys, reference=table) if keys else agg


def _headline_sweep(table, man, keys, metrics) -> list[str]:
    from jaxtvfc.views.figure import wilson
    from jaxtvfc.views.table import aggregate

    items = []
    cells = _cells(table, keys, metrics, man)
    for m in metrics:
        if _is_yes_no(table, m):
            k, n = int(table[m].sum()), len(table)
            lo, hi = wilson([k], [n])
            overall = f"{_fmt(k / n)} of the runs [{_fmt(lo[0])}, {_fmt(hi[0])}] (Wilson 95 % over {n:,} runs)"
        else:
            a = aggregate(table, by=[], metrics=[m])
            overall = (_interval_text(a[f"{m}_mean"][0], a[f"{m}_ci_low"][0], a[f"{m}_ci_high"][0])  # pyright: ignore[reportArgumentType]
                       + f" (mean over every run, 95 % t interval over {table['draw'].nunique()} draws)")
        text = f"<b>{esc(_metric_label(m))}</b>: {esc(overall)}"
        col = cells[f"{m}_mean"]
        if keys and len(cells) > 1 and bool(col.notna().any()) and bool(col.max() > col.min()):
            parts = []
            for word, i in (("lowest", col.idxmin()), ("highest", col.idxmax())):
                row = cells.loc[i]
                at = ", ".join(f"{k} = {_fmt(row[k])}" for k in keys)
                parts.append(f"{word} {_interval_text(row[f'{m}_mean'], row[f'{m}_ci_low'], row[f'{m}_ci_high'])} at {at}")
            text += "; " + esc("; ".join(parts))
        items.append(f"<li>{text}</li>")
    return items


# --- figures ------------------------------------------------------------------------------------------


def _figures(run: Path) -> list[Path]:
    figs = [f for f in list(run.glob("*.png")) + list((run / "figures").glob("*.png")) if not f.name.startswith(".")]
    return sorted(figs, key=lambda f: (len(f.relative_to(run).parts), natural(f.relative_to(run).as_posix())))


def _default_figures(run: Path, table, man, keys, metrics) -> list[tuple[bytes, str]]:
    """In-memory PNGs: per main metric a heatmap over the first two swept keys with more than one
    value (a line plot with one), titled like the CLI's."""
    from jaxtvfc.views import figure as sp
    from jaxtvfc.views.heatmap import heatmap
    from jaxtvfc.views.lines import line
    from jaxtvfc.views.style import fig_title, fit_width
    from jaxtvfc.io import save_figure

    varying = [k for k in keys if table[k].nunique() > 1]
    out = []
    if not varying:
        return out
    metrics = [m for m in metrics if table[m].astype(float).nunique() > 1][:3]  # a constant metric draws nothing
    scales = {k: a["scale"] for a in (man or {}).get("axes", []) for k in a["keys"]}
    name = (man or {}).get("name", run.name)
    for m in metrics:
        if len(varying) >= 2:
            x, y = varying[1], varying[0]
            # a third key with a few values gets a panel each, rather than being averaged over
            facet = next((k for k in varying[2:] if table[k].nunique() <= 4), None)
            averaged = sp.averaged_keys(table, keys, (x, y, facet))
            fig = heatmap(table, x, y, m, scales=scales, facet=facet,
                             title=f"{name}: {m}\n({sp.over_text(table['draw'].nunique(), averaged, table)})")
        else:
            fig = line(table, varying[0], m, scales=scales,
                          title=f"{name}: {m} ({sp.over_text(table['draw'].nunique(), [], table)})")
        fit_width(fig)
        buf = _io.BytesIO()
        with _tmp_png() as tmp:
            save_figure(fig, tmp, dpi=sp.DPI)
            buf.write(tmp.read_bytes())
        out.append((buf.getvalue(), fig_title(fig)))
        sp.close(fig)
    return out


class _tmp_png:
    def __enter__(self) -> Path:
        import tempfile

        self.dir = tempfile.TemporaryDirectory()
        return Path(self.dir.name) / "fig.png"

    def __exit__(self, *exc):
        self.dir.cleanup()


# --- Markdown -------------------------------------------------------------------------------------------


# --- tables -------------------------------------------------------------------------------------------


def _summary_sweep(table, man, keys, metrics, tid: str = "summary-table") -> str:
    cells = _cells(table, keys, metrics, man)
    extra = [c for c in ("n_runs",) if c in cells.columns]
    head = [(k, _key_label(k), "s") for k in keys]
    head += [(m, _metric_label(m) + (" (fraction, Wilson 95 %)" if _is_yes_no(table, m) else " mean [95 % t]"), "n")
             for m in metrics]
    head += [(c, "runs", "n k") for c in extra]
    ths = "".join(f'<th class="{cls}" data-name="{esc(name)}">{esc(text).replace(".", ".<wbr>")}</th>'
                  for name, text, cls in head)
    body = []
    prev = None
    for _, row in cells.head(_MAX_ROWS).iterrows():
        tds = []
        first = row[keys[0]] if keys else None
        new_group = keys and (prev is None or str(first) != str(prev))
        for j, k in enumerate(keys):
            v = row[k]
            v = v.item() if hasattr(v, "item") else v
            text = _fmt(v) if (j > 0 or new_group) else ""
            cls = "s" + (" g" if new_group else "")
            tds.append(f'<td class="{cls}" data-v="{esc(sort_value(v))}" title="{esc(_fmt(v))}">{esc(text)}</td>')
        for m in metrics:
            mean = float(row[f"{m}_mean"])  # pyright: ignore[reportArgumentType]
            tds.append(f'<td class="n{" g" if new_group else ""}" data-v="{esc(sort_value(mean))}">'
                       f'{esc(_interval_text(mean, float(row[f"{m}_ci_low"]), float(row[f"{m}_ci_high"])))}</td>')  # pyright: ignore[reportArgumentType]
        for c in extra:
            tds.append(f'<td class="n{" g" if new_group else ""}" data-v="{int(row[c])}">{int(row[c])}</td>')  # pyright: ignore[reportArgumentType]
        body.append("<tr>" + "".join(tds) + "</tr>")
        prev = first
    boxes = "".join(f'<label><input type="checkbox" data-table="{tid}" data-col="{i}" checked> {esc(text)}</label>'
                    for i, (_, text, _) in enumerate(head))
    more = (f'<p class="note">first {_MAX_ROWS} of {len(cells)} rows; the full table: jaxtvfc table.</p>'
            if len(cells) > _MAX_ROWS else "")
    caption = (f"One row per variant ({len(cells):,}), grouped by the swept keys ({', '.join(keys) or 'none'}); "
               f"each cell the mean over its {int(table['draw'].nunique())} draw(s) with the 95 % t interval over "
               "the draws (yes/no metrics: the fraction of runs with the Wilson interval). Click a head to sort; "
               "choose the columns above the table. All metrics with std: jaxtvfc table.")
    return (f'<p class="note">{esc(caption)}</p><details class="cols"><summary>columns</summary>{boxes}</details>'
            f'<div class="tbl"><table class="sortable" id="{tid}"><thead><tr>{ths}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>{more}')


def _summary_csv(run: Path) -> str:
    import pandas as pd
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    csvs = sorted(run.glob("*.csv"), key=lambda p: natural(p.name))
    for pref in ("table1.csv", "metrics_mc.csv", "throughput.csv"):
        if (run / pref).exists():
            csvs = [run / pref] + [c for c in csvs if c.name != pref]
            break
    if not csvs:
        return ""
    df = pd.read_csv(csvs[0])
    numeric = [is_numeric_dtype(df[c]) and not is_bool_dtype(df[c]) for c in df.columns]
    head = "".join(f'<th class="{"n" if n else "s"}" data-name="{esc(c)}">'
                   f'{esc(c).replace("_", "_<wbr>").replace(".", ".<wbr>")}</th>' for c, n in zip(df.columns, numeric))
    body = []
    for row in df.head(_MAX_ROWS).itertuples(index=False):
        tds = []
        for v, n in zip(row, numeric):
            v = v.item() if hasattr(v, "item") else v
            text = "" if isinstance(v, float) and v != v else _fmt(v)
            tds.append(f'<td class="{"n" if n else "s"}" data-v="{esc(sort_value(v))}">{esc(text)}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
    shown = _CSV_COLUMNS
    boxes = "".join(f'<label><input type="checkbox" data-table="summary-table" data-col="{i}"'
                    f'{" checked" if i < shown else ""}> {esc(c)}</label>' for i, c in enumerate(df.columns))
    more = (f" The first {shown} of its {len(df.columns)} columns are shown; choose the others under columns."
            if len(df.columns) > shown else "")
    return (f'<p class="note">{esc(csvs[0].name)} (numbers to 4 significant digits; click a head to sort).{esc(more)}'
            f'</p><details class="cols"{" open" if more else ""}><summary>columns</summary>{boxes}</details>'
            f'<div class="tbl"><table class="sortable" id="summary-table"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>')


# --- provenance and configuration ------------------------------------------------------------------


def _provenance(manifest: Optional[dict], name: str) -> str:
    if not manifest:
        return '<p class="note">no manifest in this directory: no provenance recorded.</p>'
    m = manifest
    rows = []

    def add(k, v):
        if v not in (None, "", {}, []):
            rows.append(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>")

    add("command line", _command_line(m))
    recorded = m.get("sessions")
    sessions = recorded if isinstance(recorded, list) else []
    devices = sorted({str(s.get("devices")) for s in sessions if s.get("devices") is not None})
    add("devices", ", ".join(devices) + (" (per session)" if len(sessions) > 1 else "") if devices else m.get("devices"))
    add("executor", ", ".join(sorted({str(s.get("executor")) for s in sessions if s.get("executor")})))
    if m.get("chunk_size") is not None:
        groups = m.get("groups") or []
        per = sorted({int(g["chunk_size"]) for g in groups if isinstance(g, dict) and g.get("chunk_size")})
        add("chunk size", f"{m['chunk_size']} (runs per chunk; per group: {', '.join(map(str, per))})" if per
            else m["chunk_size"])
    peak = m.get("peak_rss_bytes")
    if isinstance(peak, (int, float)):
        add("peak memory", f"{peak / 2**20:,.0f} MiB (peak resident set size)")
    else:
        add("peak memory", "not recorded by this command")
    if m.get("memory_estimate_bytes"):
        add("memory estimate", f"{m['memory_estimate_bytes'] / 2**20:,.0f} MiB")
    wall = _wall_s(m)
    add("wall time", f"{wall:,.1f} s" if wall is not None else None)
    for k in ("compile_s", "simulate_s"):
        if m.get(k) is not None:
            add(k.replace("_s", " [s]"), m[k])
    add("sessions", f"{len(sessions)} ({sum(int(s.get('ran', 0)) for s in sessions)} chunk(s) run)" if sessions else None)
    for k, v in (m.get("versions") or {}).items():
        add(f"{k} version", v)
    git = m.get("git") or {}
    if isinstance(git, dict) and git.get("commit"):
        add("git revision", git["commit"] + (" (uncommitted changes)" if git.get("dirty") else ""))
    elif isinstance(m.get("git_sha"), str):
        add("git revision", m["git_sha"])
    host = m.get("host") or {}
    if isinstance(host, dict):
        add("host", ", ".join(str(host[k]) for k in ("name", "platform", "backend") if host.get(k)))
    add("precision", m.get("precision") or ("float64" if m.get("x64") else None))
    add("started", m.get("started"))
    add("finished", m.get("finished"))
    add("seeds", m.get("seeds"))
    add("noise", m.get("noise"))
    add("spec hash", m.get("spec_hash"))
    return (f"<dl>{''.join(rows)}</dl><details><summary>{esc(name)} (full)</summary>"
            f"<pre>{esc(json.dumps(m, indent=1, default=str))}</pre></details>")


def _config(run: Path, manifest: Optional[dict]) -> str:
    parts = []
    for fname, title in (("spec.toml", "Spec as given (spec.toml)"),
                         ("resolved.toml", "Resolved configuration (resolved.toml)"), ("scenario.toml", "scenario.toml")):
        p = run / fname
        if p.exists():
            parts.append(f"<details><summary>{esc(title)}</summary><pre>{esc(p.read_text())}</pre></details>")
    if manifest:
        shown = {k: manifest[k] for k in ("scenario", "config", "params", "quick", "groups") if k in manifest}
        if shown and not (run / "resolved.toml").exists():
            parts.append("<details><summary>Configuration recorded in the manifest</summary>"
                         f"<pre>{esc(json.dumps(shown, indent=1, default=str))}</pre></details>")
    return "".join(parts) or '<p class="note">no spec or configuration file in this directory.</p>'


def _data_files(run: Path) -> list[Path]:
    return [p for p in sorted(run.iterdir(), key=lambda p: natural(p.name))
            if p.is_file() and p.suffix in _DATA_SUFFIXES and not p.name.startswith(".") and p.name != "report.html"]


# --- the page -----------------------------------------------------------------------------------------


def _run_metrics(run: Path) -> tuple[list[str], str]:
    """Headline items and a table of a ``jaxtvfc run``'s ``metrics.json``."""
    doc = _read_json(run / "metrics.json")
    if not doc:
        return [], ""
    from jaxtvfc.views.figure import metric_label as label

    scalars = [(k, v) for k, v in doc.items() if not isinstance(v, (list, dict))]
    items = []
    for k in MAIN_METRICS + ("detected", "detection_delay"):
        if k in doc and not isinstance(doc[k], (list, dict)):
            name = _plain(label(k)).replace(" [fraction of runs]", "")  # one run: yes or no
            items.append(f"<li><b>{esc(name)}</b>: {esc('not happened' if doc[k] is None else _fmt(doc[k]))}</li>")
    rows = "".join(f'<tr><td class="s">{esc(k)}</td><td class="n">{esc("null" if v is None else _fmt(v))}</td></tr>'
                   for k, v in scalars)
    table = ('<p class="note">metrics.json: one run, one seed, so no interval (several draws: jaxtvfc sweep or '
             'jaxtvfc triangle --seeds K).</p><div class="tbl"><table id="metrics-table"><thead><tr><th class="s">metric'
             f'</th><th class="n">value</th></tr></thead><tbody>{rows}</tbody></table></div>')
    return items, table


def _title(run: Path, m: dict) -> str:
    """The page's title: the run's name, else its scenario's, else the folder's."""
    title = m.get("name")
    if not title and isinstance(m.get("scenario"), dict):
        title = m["scenario"].get("name")
    return title or run.resolve().name


def _headline(run: Path, manifest: Optional[dict], kind: str, title: str, md: str, sweep) -> list[str]:
    """The headline block (what was run, how many runs, the wall time, the key numbers) and the
    Metrics section of a ``jaxtvfc run``."""
    m = manifest or {}
    facts = [f"jaxtvfc {kind}"]
    items: list[str] = []
    if sweep is not None:
        table, man, keys, metrics = sweep
        facts.append(f"{len(table):,} runs ({table['variant'].nunique():,} variants x {table['draw'].nunique()} "
                     f"draws; swept: {', '.join(keys) or 'nothing'})")
        items = _headline_sweep(table, man, keys, metrics)
    run_items, run_table = _run_metrics(run)
    items += run_items
    if m.get("command") == "run":
        facts.append(f"one run, seed {m.get('seed')}")
    wall = _wall_s(m)
    if wall is not None:
        facts.append(f"{wall:,.1f} s wall")
    cmd = _command_line(m)
    head = [f"<h1>{esc(title)}</h1>", '<div class="headline">', f"<p>{esc('; '.join(facts))}.</p>"]
    if cmd:
        head.append(f"<p>Command: <code>{esc(cmd)}</code></p>")
    elif manifest:
        head.append(f'<p class="note">The command line is not recorded by jaxtvfc {esc(kind)} (see Provenance).</p>')
    if items:
        head.append("<p>Key numbers:</p><ul>" + "".join(items) + "</ul>")
    elif md:
        claims = verdicts(md)
        if claims:
            head.append("<p>Key numbers: " + esc(claims) + ", each with its numbers in the "
                        '<a href="#report">report</a> below (REPORT.md).</p>')
        else:
            head.append('<p>The numbers are in the <a href="#report">report</a> below (REPORT.md).</p>')
    head.append("</div>")
    sections = ["".join(head)]
    if run_table:
        sections.append(f'<h2 id="metrics">Metrics</h2>{run_table}')
    return sections


def _figures_section(run: Path, md: str, sweep) -> list[str]:
    """The Figures section: the directory's PNGs, captioned, else a sweep's default figures."""
    from jaxtvfc.views.style import png_title

    alts = md_alts(md)
    figs = _figures(run)
    items_html = []
    for f in figs:
        data = f.read_bytes()
        rel = f.relative_to(run).as_posix()
        caption = _plain(png_title(f)) or alts.get(f.name) or f.stem.replace("_", " ")
        pdf = f.with_suffix(".pdf")
        link = (f' (<a href="{esc(rel)}">{esc(rel)}</a>' + (f', <a href="{esc(pdf.relative_to(run).as_posix())}">PDF</a>'
                if pdf.exists() else "") + ")")
        items_html.append(figure_html(data, caption, rel, link))
    note = ""
    if not figs and sweep is not None:
        table, man, keys, metrics = sweep
        for data, caption in _default_figures(run, table, man, keys, metrics):
            items_html.append(figure_html(data, _plain(caption), _plain(caption)))
        note = ('<p class="note">Default figures, drawn for this page (the run directory has none of its own; '
                "jaxtvfc heatmap / plot line draw others into figures/).</p>")
    if not items_html:
        return []
    return [f'<h2 id="figures">Figures ({len(items_html)})</h2>{note}' + "".join(items_html)]


def build_html(run) -> str:
    """The report page of a run directory (see the module docstring), as text.

    Raises:
        OutputError: (field RUN_DIR) not a run directory.
    """
    from jaxtvfc.io import OutputError

    run = Path(run)
    if not run.is_dir() or not any((run / n).exists() for n in _MARKERS):
        raise OutputError(str(run), "not a run directory: expected a folder written by jaxtvfc sweep, sensitivity, "
                          f"paper, run or the studies (one holding {', '.join(_MARKERS)})"
                          + ("" if run.is_dir() else "; it does not exist"))
    manifest, mname = _manifest(run)
    title = _title(run, manifest or {})
    md_path = run / "REPORT.md"
    md = md_path.read_text() if md_path.exists() else ""
    sweep = _sweep(run) if (run / "table.parquet").exists() else None
    sections = _headline(run, manifest, _kind(run, manifest), title, md, sweep)
    if md:
        sections.append(f'<h2 id="report">Report (REPORT.md)</h2><div class="md">{embed_md_images(markdown(md))}'
                        "</div>")
    sections += _figures_section(run, md, sweep)
    if sweep is not None:
        table, man, keys, metrics = sweep
        sections.append(f'<h2 id="summary">Summary</h2>{_summary_sweep(table, man, keys, metrics)}')
    else:
        csv = _summary_csv(run)
        if csv:
            sections.append(f'<h2 id="summary">Summary</h2>{csv}')
    sections.append(f'<h2 id="provenance">Provenance</h2>{_provenance(manifest, mname)}')
    sections.append(f'<h2 id="config">Configuration</h2>{_config(run, manifest)}')
    files = _data_files(run)
    if files:
        lis = "".join(f'<li><a href="{esc(p.name)}">{esc(p.name)}</a> ({p.stat().st_size:,} bytes)</li>' for p in files)
        sections.append(f'<h2 id="data">Data files</h2><ul>{lis}</ul>')
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{esc(title)}: jaxtvfc report</title><style>{CSS}</style></head>\n<body>\n"
            + "\n".join(sections) + f"\n<script>{JS}</script>\n</body></html>\n")


def write_report(run, path=None) -> Path:
    """Write the report page (default ``RUN_DIR/report.html``, atomically); returns its path.

    Raises:
        OutputError: not a run directory.
    """
    from jaxtvfc.io import atomic_write_text

    page = build_html(run)
    target = Path(path) if path is not None else Path(run) / "report.html"
    atomic_write_text(target, page)
    return target
