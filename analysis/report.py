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
   :func:`jaxtvfc.analysis.style.tag_png`), else its alt text in ``REPORT.md``, else its name;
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

import base64
import html
import io as _io
import json
import re
import shlex
from datetime import datetime
from pathlib import Path
from typing import Any, Optional

__all__ = ["MAIN_METRICS", "build_html", "write_report"]

MAIN_METRICS = ("restoration", "time_to_recover", "min_index", "recovered", "diverged")
"""The metrics of the headline and the default figures (those the table has, in this order)."""

_DATA_SUFFIXES = (".parquet", ".csv", ".json", ".md", ".toml", ".txt", ".gz")
_MAX_ROWS = 2000
_CSV_COLUMNS = 10  # a CSV table shows its first 10 columns; the reader chooses the others
_MARKERS = ("manifest.json", "run_info.json", "table.parquet", "REPORT.md")

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:1100px;padding:1em 1.5em;color:#222}
h1{font-size:1.5em;margin:.3em 0}h2{font-size:1.15em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
pre{background:#f6f8fa;padding:.7em;overflow:auto;max-height:26em;font-size:12px;border:1px solid #e3e3e3;white-space:pre-wrap;word-break:break-word}
table{border-collapse:collapse;font-size:12px;margin:.5em 0;max-width:100%}td,th{border:1px solid #ddd;padding:2px 6px;text-align:right;overflow-wrap:anywhere}
th{background:#f0f0f0;vertical-align:bottom}table.sortable th{cursor:pointer;user-select:none}th.asc:after{content:" \\25B2"}th.desc:after{content:" \\25BC"}
td.s,th.s{text-align:left}td.g{border-top:2px solid #999}.tbl{max-width:100%}
figure{margin:1.2em 0}figure img{max-width:100%;height:auto;border:1px solid #eee}figcaption{font-size:12px;color:#444}
dl{display:grid;grid-template-columns:max-content minmax(0,1fr);gap:2px 1em}dt{font-weight:600}dd{margin:0;overflow-wrap:anywhere}
.note{color:#666;font-size:12px}.headline{background:#f6f8fa;border:1px solid #e3e3e3;padding:.6em 1em}
.headline ul{margin:.3em 0;padding-left:1.3em}.cols label{margin-right:1em;white-space:nowrap;font-size:12px}
.md table{font-size:12px}.md td,.md th{overflow-wrap:break-word}.md img{max-width:100%}code{font-size:12px;overflow-wrap:anywhere}
th.k,td.n{white-space:nowrap;overflow-wrap:normal}
"""

_JS = """
(function(){
  function vec(t){if(t.charAt(0)!=='[')return null;try{var a=JSON.parse(t);return Array.isArray(a)?a:null;}catch(e){return null;}}
  function key(td){var t=td.getAttribute('data-v');if(t===null)t=td.textContent;var a=vec(t);if(a)return {k:2,v:a};
    var x=parseFloat(t);return isNaN(x)?{k:0,v:t}:{k:1,v:x};}
  function cmp(p,q){if(p.k===2&&q.k===2){for(var i=0;i<Math.min(p.v.length,q.v.length);i++){if(p.v[i]!==q.v[i])return p.v[i]-q.v[i];}
      return p.v.length-q.v.length;}
    if(p.k===1&&q.k===1)return p.v-q.v;if(p.k!==q.k)return q.k-p.k;return p.v<q.v?-1:(p.v>q.v?1:0);}
  function sortBy(table,col,desc){
    var body=table.tBodies[0];var rows=Array.prototype.slice.call(body.rows);
    rows.sort(function(a,b){var r=cmp(key(a.cells[col]),key(b.cells[col]));return desc?-r:r;});
    rows.forEach(function(r){body.appendChild(r);});
    var ths=table.tHead.rows[0].cells;for(var i=0;i<ths.length;i++){ths[i].className=ths[i].className.replace(/ ?(asc|desc)/g,'');}
    ths[col].className+=(desc?' desc':' asc');table.setAttribute('data-sorted',(desc?'-':'')+ths[col].getAttribute('data-name'));
    body.querySelectorAll('td.g').forEach(function(td){td.className=td.className.replace(/ ?g/,'');});}
  function show(table,col,on){for(var r=0;r<table.rows.length;r++){var c=table.rows[r].cells[col];if(c)c.style.display=on?'':'none';}}
  function measure(){
    var boxes=[];document.querySelectorAll('figure img').forEach(function(img){var r=img.getBoundingClientRect();
      boxes.push([Math.round(r.left+window.scrollX),Math.round(r.top+window.scrollY),Math.round(r.width),Math.round(r.height),img.complete&&img.naturalWidth>0]);});
    document.body.setAttribute('data-figure-boxes',JSON.stringify(boxes));
    var over=[];document.querySelectorAll('table').forEach(function(t){var p=t.parentElement;
      over.push([t.id||t.className||'table',Math.max(t.scrollWidth-p.clientWidth,0),Math.max(p.scrollWidth-p.clientWidth,0)]);});
    document.body.setAttribute('data-table-overflow',JSON.stringify(over));}
  function init(){
    var tables=document.querySelectorAll('table.sortable');
    tables.forEach(function(table){var ths=table.tHead.rows[0].cells;
      for(var i=0;i<ths.length;i++){(function(c){ths[c].addEventListener('click',function(){
        sortBy(table,c,/ asc/.test(ths[c].className));});})(i);}});
    document.querySelectorAll('.cols input').forEach(function(box){var t=document.getElementById(box.getAttribute('data-table'));
      var c=parseInt(box.getAttribute('data-col'),10);show(t,c,box.checked);
      box.addEventListener('change',function(){show(t,c,box.checked);measure();});});
    var m=/sort=(-?)(.+)$/.exec(decodeURIComponent(window.location.hash||''));
    if(m&&tables.length){var ths=tables[0].tHead.rows[0].cells;
      for(var i=0;i<ths.length;i++){if(ths[i].getAttribute('data-name')===m[2]){sortBy(tables[0],i,m[1]==='-');}}}
    measure();
    document.body.setAttribute('data-ready','1');}
  window.addEventListener('load',init);
})();
"""


def _esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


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
    from jaxtvfc.analysis.style import fmt_value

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
    from jaxtvfc.analysis.sweep_plots import _metric_label as label

    return _plain(label(metric))


def _key_label(key: str) -> str:
    from jaxtvfc.analysis.sweep_plots import key_unit

    u = key_unit(key)
    return f"{key} [{u}]" if u else key


def _sweep(run: Path):
    from jaxtvfc.analysis import sweep_tables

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
    from jaxtvfc.analysis import rows as _rows
    from jaxtvfc.analysis.sweep_plots import wilson
    from jaxtvfc.analysis.sweep_tables import aggregate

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
    from jaxtvfc.analysis.sweep_plots import wilson
    from jaxtvfc.analysis.sweep_tables import aggregate

    items = []
    cells = _cells(table, keys, metrics, man)
    for m in metrics:
        if _is_yes_no(table, m):
            k, n = int(table[m].sum()), len(table)
            lo, hi = wilson([k], [n])
            overall = f"{_fmt(k / n)} of the runs [{_fmt(lo[0])}, {_fmt(hi[0])}] (Wilson 95 % over {n:,} runs)"
        else:
            a = aggregate(table, by=[], metrics=[m])
            overall = (_interval_text(a[f"{m}_mean"][0], a[f"{m}_ci_low"][0], a[f"{m}_ci_high"][0])
                       + f" (mean over every run, 95 % t interval over {table['draw'].nunique()} draws)")
        text = f"<b>{_esc(_metric_label(m))}</b>: {_esc(overall)}"
        col = cells[f"{m}_mean"]
        if keys and len(cells) > 1 and col.notna().any() and col.max() > col.min():
            parts = []
            for word, i in (("lowest", col.idxmin()), ("highest", col.idxmax())):
                row = cells.loc[i]
                at = ", ".join(f"{k} = {_fmt(row[k])}" for k in keys)
                parts.append(f"{word} {_interval_text(row[f'{m}_mean'], row[f'{m}_ci_low'], row[f'{m}_ci_high'])} at {at}")
            text += "; " + _esc("; ".join(parts))
        items.append(f"<li>{text}</li>")
    return items


# --- figures ------------------------------------------------------------------------------------------


def _natural(text: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def _figures(run: Path) -> list[Path]:
    figs = [f for f in list(run.glob("*.png")) + list((run / "figures").glob("*.png")) if not f.name.startswith(".")]
    return sorted(figs, key=lambda f: (len(f.relative_to(run).parts), _natural(f.relative_to(run).as_posix())))


def _png_size_in(data: bytes) -> Optional[tuple[float, float]]:
    """(width, height) in inches from a PNG's IHDR and pHYs (None without pHYs)."""
    import struct

    if data[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    w, h = struct.unpack(">II", data[16:24])
    pos = 8
    while pos + 8 <= len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        if kind == b"pHYs":
            px, py, unit = struct.unpack(">IIB", data[pos + 8:pos + 17])
            if unit == 1 and px > 0 and py > 0:
                return w / (px * 0.0254), h / (py * 0.0254)
            return None
        if kind == b"IDAT":
            return None
        pos += 12 + n
    return None


def _md_alts(md: str) -> dict[str, str]:
    """Image file -> its alt text in REPORT.md (``![alt](file.png)``)."""
    return {Path(src).name: alt for alt, src in re.findall(r"!\[([^\]]*)\]\(([^)\s]+\.png)\)", md)}


def _figure_html(data: bytes, caption: str, alt: str, link: str = "") -> str:
    size = _png_size_in(data)
    style = f' style="width:{size[0]:.2f}in"' if size else ""
    b64 = base64.b64encode(data).decode("ascii")
    return (f'<figure><img alt="{_esc(alt)}"{style} src="data:image/png;base64,{b64}">'
            f"<figcaption>{_esc(caption)}{link}</figcaption></figure>")


def _default_figures(run: Path, table, man, keys, metrics) -> list[tuple[bytes, str]]:
    """In-memory PNGs: per main metric a heatmap over the first two swept keys with more than one
    value (a line plot with one), titled like the CLI's."""
    from jaxtvfc.analysis import sweep_plots as sp
    from jaxtvfc.analysis.style import fig_title, fit_width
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
            fig = sp.heatmap(table, x, y, m, scales=scales, facet=facet,
                             title=f"{name}: {m}\n({sp._over_text(table['draw'].nunique(), averaged, table)})")
        else:
            fig = sp.line(table, varying[0], m, scales=scales,
                          title=f"{name}: {m} ({sp._over_text(table['draw'].nunique(), [], table)})")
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


def _markdown(text: str) -> str:
    """REPORT.md as HTML: markdown-it-py (CommonMark + tables) where installed, else a small
    converter (headings, paragraphs, lists, pipe tables, fenced and indented code, inline code,
    emphasis, links)."""
    try:
        from markdown_it import MarkdownIt
    except ImportError:  # pragma: no cover - markdown-it-py comes with the dev tools
        return _mini_markdown(text)
    return MarkdownIt("commonmark", {"html": False}).enable("table").render(text)


def _inline(s: str) -> str:
    s = _esc(s)
    s = re.sub(r"`([^`]+)`", r"<code>\1</code>", s)
    s = re.sub(r"\*\*([^*]+)\*\*", r"<strong>\1</strong>", s)
    s = re.sub(r"(?<![\w*])\*([^*]+)\*(?!\w)", r"<em>\1</em>", s)
    s = re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r'<img alt="\1" src="\2">', s)
    return re.sub(r"\[([^\]]+)\]\(([^)]+)\)", r'<a href="\2">\1</a>', s)


def _mini_markdown(text: str) -> str:
    out, para, lines, i = [], [], text.split("\n"), 0

    def flush():
        if para:
            out.append("<p>" + _inline(" ".join(para)) + "</p>")
            para.clear()

    while i < len(lines):
        ln = lines[i]
        if ln.startswith("```"):
            flush()
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            out.append("<pre><code>" + _esc("\n".join(lines[i + 1:j])) + "</code></pre>")
            i = j + 1
            continue
        m = re.match(r"^(#{1,6})\s+(.*)$", ln)
        if m:
            flush()
            out.append(f"<h{len(m.group(1))}>{_inline(m.group(2))}</h{len(m.group(1))}>")
        elif ln.startswith("|") and i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|\s*$", lines[i + 1]):
            flush()
            head = [c.strip() for c in ln.strip().strip("|").split("|")]
            body = []
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                body.append([c.strip() for c in lines[i].strip().strip("|").split("|")])
                i += 1
            out.append("<table><thead><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr></thead><tbody>"
                       + "".join("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</tbody></table>")
            continue
        elif re.match(r"^\s*[-*]\s+", ln):
            flush()
            items = []
            while i < len(lines) and re.match(r"^\s*[-*]\s+", lines[i]):
                items.append(re.sub(r"^\s*[-*]\s+", "", lines[i]))
                i += 1
            out.append("<ul>" + "".join(f"<li>{_inline(t)}</li>" for t in items) + "</ul>")
            continue
        elif ln.startswith("    ") and not para:
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            out.append("<pre><code>" + _esc("\n".join(x[4:] for x in lines[i:j]).rstrip()) + "</code></pre>")
            i = j
            continue
        elif not ln.strip():
            flush()
        else:
            para.append(ln.strip())
        i += 1
    flush()
    return "\n".join(out)


def _embed_md_images(rendered: str) -> str:
    """Images REPORT.md references are shown in the Figures section (captioned, sized): in the
    rendered report they become links to the file."""
    def sub(m):
        tag = m.group(0)
        src = re.search(r'src="([^"]*)"', tag)
        alt = re.search(r'alt="([^"]*)"', tag)
        target = src.group(1) if src else ""
        return f'<a href="{target}">[figure: {(alt.group(1) if alt else "") or target}]</a>'

    return re.sub(r"<img[^>]*>", sub, rendered)


# --- tables -------------------------------------------------------------------------------------------


def _sort_value(v) -> str:
    import math

    from jaxtvfc.analysis.rows import as_vector

    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    vec = as_vector(v)
    if vec is not None:
        return json.dumps(list(vec))
    return str(v)


def _summary_sweep(table, man, keys, metrics, tid: str = "summary-table") -> str:
    cells = _cells(table, keys, metrics, man)
    extra = [c for c in ("n_runs",) if c in cells.columns]
    head = [(k, _key_label(k), "s") for k in keys]
    head += [(m, _metric_label(m) + (" (fraction, Wilson 95 %)" if _is_yes_no(table, m) else " mean [95 % t]"), "n")
             for m in metrics]
    head += [(c, "runs", "n k") for c in extra]
    ths = "".join(f'<th class="{cls}" data-name="{_esc(name)}">{_esc(text).replace(".", ".<wbr>")}</th>'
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
            tds.append(f'<td class="{cls}" data-v="{_esc(_sort_value(v))}" title="{_esc(_fmt(v))}">{_esc(text)}</td>')
        for m in metrics:
            mean = float(row[f"{m}_mean"])
            tds.append(f'<td class="n{" g" if new_group else ""}" data-v="{_esc(_sort_value(mean))}">'
                       f'{_esc(_interval_text(mean, float(row[f"{m}_ci_low"]), float(row[f"{m}_ci_high"])))}</td>')
        for c in extra:
            tds.append(f'<td class="n{" g" if new_group else ""}" data-v="{int(row[c])}">{int(row[c])}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
        prev = first
    boxes = "".join(f'<label><input type="checkbox" data-table="{tid}" data-col="{i}" checked> {_esc(text)}</label>'
                    for i, (_, text, _) in enumerate(head))
    more = (f'<p class="note">first {_MAX_ROWS} of {len(cells)} rows; the full table: jaxtvfc table.</p>'
            if len(cells) > _MAX_ROWS else "")
    caption = (f"One row per variant ({len(cells):,}), grouped by the swept keys ({', '.join(keys) or 'none'}); "
               f"each cell the mean over its {int(table['draw'].nunique())} draw(s) with the 95 % t interval over "
               "the draws (yes/no metrics: the fraction of runs with the Wilson interval). Click a head to sort; "
               "choose the columns above the table. All metrics with std: jaxtvfc table.")
    return (f'<p class="note">{_esc(caption)}</p><details class="cols"><summary>columns</summary>{boxes}</details>'
            f'<div class="tbl"><table class="sortable" id="{tid}"><thead><tr>{ths}</tr></thead>'
            f'<tbody>{"".join(body)}</tbody></table></div>{more}')


def _summary_csv(run: Path) -> str:
    import pandas as pd
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    csvs = sorted(run.glob("*.csv"), key=lambda p: _natural(p.name))
    for pref in ("table1.csv", "metrics_mc.csv", "throughput.csv"):
        if (run / pref).exists():
            csvs = [run / pref] + [c for c in csvs if c.name != pref]
            break
    if not csvs:
        return ""
    df = pd.read_csv(csvs[0])
    numeric = [is_numeric_dtype(df[c]) and not is_bool_dtype(df[c]) for c in df.columns]
    head = "".join(f'<th class="{"n" if n else "s"}" data-name="{_esc(c)}">'
                   f'{_esc(c).replace("_", "_<wbr>").replace(".", ".<wbr>")}</th>' for c, n in zip(df.columns, numeric))
    body = []
    for row in df.head(_MAX_ROWS).itertuples(index=False):
        tds = []
        for v, n in zip(row, numeric):
            v = v.item() if hasattr(v, "item") else v
            text = "" if isinstance(v, float) and v != v else _fmt(v)
            tds.append(f'<td class="{"n" if n else "s"}" data-v="{_esc(_sort_value(v))}">{_esc(text)}</td>')
        body.append("<tr>" + "".join(tds) + "</tr>")
    shown = _CSV_COLUMNS
    boxes = "".join(f'<label><input type="checkbox" data-table="summary-table" data-col="{i}"'
                    f'{" checked" if i < shown else ""}> {_esc(c)}</label>' for i, c in enumerate(df.columns))
    more = (f" The first {shown} of its {len(df.columns)} columns are shown; choose the others under columns."
            if len(df.columns) > shown else "")
    return (f'<p class="note">{_esc(csvs[0].name)} (numbers to 4 significant digits; click a head to sort).{_esc(more)}'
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
            rows.append(f"<dt>{_esc(k)}</dt><dd>{_esc(v)}</dd>")

    add("command line", _command_line(m))
    sessions = m.get("sessions") if isinstance(m.get("sessions"), list) else []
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
    return (f"<dl>{''.join(rows)}</dl><details><summary>{_esc(name)} (full)</summary>"
            f"<pre>{_esc(json.dumps(m, indent=1, default=str))}</pre></details>")


def _config(run: Path, manifest: Optional[dict]) -> str:
    parts = []
    for fname, title in (("spec.toml", "Spec as given (spec.toml)"),
                         ("resolved.toml", "Resolved configuration (resolved.toml)"), ("scenario.toml", "scenario.toml")):
        p = run / fname
        if p.exists():
            parts.append(f"<details><summary>{_esc(title)}</summary><pre>{_esc(p.read_text())}</pre></details>")
    if manifest:
        shown = {k: manifest[k] for k in ("scenario", "config", "params", "quick", "groups") if k in manifest}
        if shown and not (run / "resolved.toml").exists():
            parts.append("<details><summary>Configuration recorded in the manifest</summary>"
                         f"<pre>{_esc(json.dumps(shown, indent=1, default=str))}</pre></details>")
    return "".join(parts) or '<p class="note">no spec or configuration file in this directory.</p>'


def _data_files(run: Path) -> list[Path]:
    return [p for p in sorted(run.iterdir(), key=lambda p: _natural(p.name))
            if p.is_file() and p.suffix in _DATA_SUFFIXES and not p.name.startswith(".") and p.name != "report.html"]


# --- the page -----------------------------------------------------------------------------------------


def _verdicts(md: str) -> str:
    """``"19 claims: 12 supported, 4 partly, 3 contradicted"`` from a REPORT.md table with a
    ``verdict`` column (``""`` without one)."""
    from collections import Counter

    lines = md.split("\n")
    for i, ln in enumerate(lines):
        cells = [c.strip().lower() for c in ln.strip().strip("|").split("|")] if ln.startswith("|") else []
        if "verdict" in cells and i + 1 < len(lines) and re.match(r"^\|[\s:|-]+\|\s*$", lines[i + 1]):
            col = cells.index("verdict")
            got = []
            for row in lines[i + 2:]:
                if not row.startswith("|"):
                    break
                parts = [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]
                if len(parts) > col:
                    got.append(re.sub(r"[*_`]", "", parts[col]).strip() or "none")
            if got:
                counts = Counter(got)
                return f"{len(got)} claims: " + ", ".join(f"{n} {v}" for v, n in counts.most_common())
    return ""


def _run_metrics(run: Path) -> tuple[list[str], str]:
    """Headline items and a table of a ``jaxtvfc run``'s ``metrics.json``."""
    doc = _read_json(run / "metrics.json")
    if not doc:
        return [], ""
    from jaxtvfc.analysis.sweep_plots import _metric_label as label

    scalars = [(k, v) for k, v in doc.items() if not isinstance(v, (list, dict))]
    items = []
    for k in MAIN_METRICS + ("detected", "detection_delay"):
        if k in doc and not isinstance(doc[k], (list, dict)):
            name = _plain(label(k)).replace(" [fraction of runs]", "")  # one run: yes or no
            items.append(f"<li><b>{_esc(name)}</b>: {_esc('not happened' if doc[k] is None else _fmt(doc[k]))}</li>")
    rows = "".join(f'<tr><td class="s">{_esc(k)}</td><td class="n">{_esc("null" if v is None else _fmt(v))}</td></tr>'
                   for k, v in scalars)
    table = ('<p class="note">metrics.json: one run, one seed, so no interval (several draws: jaxtvfc sweep or '
             'jaxtvfc triangle --seeds K).</p><div class="tbl"><table id="metrics-table"><thead><tr><th class="s">metric'
             f'</th><th class="n">value</th></tr></thead><tbody>{rows}</tbody></table></div>')
    return items, table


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
    m = manifest or {}
    kind = _kind(run, manifest)
    title = m.get("name")
    if not title and isinstance(m.get("scenario"), dict):
        title = m["scenario"].get("name")
    title = title or run.resolve().name
    md_path = run / "REPORT.md"
    md = md_path.read_text() if md_path.exists() else ""

    # Headline.
    facts = [f"jaxtvfc {kind}"]
    items: list[str] = []
    sweep = None
    if (run / "table.parquet").exists():
        sweep = _sweep(run)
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
    head = [f"<h1>{_esc(title)}</h1>", '<div class="headline">', f"<p>{_esc('; '.join(facts))}.</p>"]
    if cmd:
        head.append(f"<p>Command: <code>{_esc(cmd)}</code></p>")
    elif manifest:
        head.append(f'<p class="note">The command line is not recorded by jaxtvfc {_esc(kind)} (see Provenance).</p>')
    if items:
        head.append("<p>Key numbers:</p><ul>" + "".join(items) + "</ul>")
    elif md:
        verdicts = _verdicts(md)
        if verdicts:
            head.append("<p>Key numbers: " + _esc(verdicts) + ", each with its numbers in the "
                        '<a href="#report">report</a> below (REPORT.md).</p>')
        else:
            head.append('<p>The numbers are in the <a href="#report">report</a> below (REPORT.md).</p>')
    head.append("</div>")
    sections = ["".join(head)]
    if run_table:
        sections.append(f'<h2 id="metrics">Metrics</h2>{run_table}')
    if md:
        sections.append(f'<h2 id="report">Report (REPORT.md)</h2><div class="md">{_embed_md_images(_markdown(md))}'
                        "</div>")

    # Figures.
    alts = _md_alts(md)
    from jaxtvfc.analysis.style import png_title

    figs = _figures(run)
    items_html = []
    for f in figs:
        data = f.read_bytes()
        rel = f.relative_to(run).as_posix()
        caption = _plain(png_title(f)) or alts.get(f.name) or f.stem.replace("_", " ")
        pdf = f.with_suffix(".pdf")
        link = (f' (<a href="{_esc(rel)}">{_esc(rel)}</a>' + (f', <a href="{_esc(pdf.relative_to(run).as_posix())}">PDF</a>'
                if pdf.exists() else "") + ")")
        items_html.append(_figure_html(data, caption, rel, link))
    note = ""
    if not figs and sweep is not None:
        table, man, keys, metrics = sweep
        for data, caption in _default_figures(run, table, man, keys, metrics):
            items_html.append(_figure_html(data, _plain(caption), _plain(caption)))
        note = ('<p class="note">Default figures, drawn for this page (the run directory has none of its own; '
                "jaxtvfc heatmap / plot line draw others into figures/).</p>")
    if items_html:
        sections.append(f'<h2 id="figures">Figures ({len(items_html)})</h2>{note}' + "".join(items_html))

    # Summary table.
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
        lis = "".join(f'<li><a href="{_esc(p.name)}">{_esc(p.name)}</a> ({p.stat().st_size:,} bytes)</li>' for p in files)
        sections.append(f'<h2 id="data">Data files</h2><ul>{lis}</ul>')
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{_esc(title)}: jaxtvfc report</title><style>{_CSS}</style></head>\n<body>\n"
            + "\n".join(sections) + f"\n<script>{_JS}</script>\n</body></html>\n")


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
