"""One self-contained static HTML page per run directory (``jaxtvfc report RUN_DIR``; host side).

:func:`write_report` reads a run directory of ``jaxtvfc sweep`` / ``jaxtvfc sensitivity SPEC``
(``manifest.json``, ``spec.toml``, ``resolved.toml``, ``table.parquet``), of ``jaxtvfc paper`` or
``jaxtvfc run`` (``run_info.json``, ``REPORT.md``, CSV tables) or any folder of results, and writes
``RUN_DIR/report.html`` with

* the spec as given and the resolved configuration (``spec.toml``, ``resolved.toml``, or the
  scenario/arguments recorded in the manifest);
* provenance: versions, git revision, host, precision, started/finished and wall time (from the
  manifest);
* a summary table, sortable in the page by clicking a column head (a few lines of inline
  JavaScript, no server, no network): the aggregate over draws of a sweep
  (:func:`jaxtvfc.analysis.sweep_tables.aggregate`, one row per variant), else the first CSV
  table of the directory;
* every figure of the run (``*.png`` in the directory and in ``figures/``), embedded as data URIs
  so the page is one file that can be mailed or archived;
* relative links to the data files (``*.parquet``, ``*.csv``, ``*.json``, ``*.md``).

The page holds no timestamp of its own (the manifest's times are the run's), so two reports of
the same run are the same bytes; links are relative, so the folder can move. On load the script sets ``data-ready="1"`` on ``<body>`` and records the
bounding boxes of the figures in ``data-figure-boxes`` (JSON), which the browser test reads back
with ``--dump-dom``; a URL fragment ``#sort=COLUMN`` (``#sort=-COLUMN``: descending) sorts the table
on load.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any, Optional

__all__ = ["build_html", "write_report"]

_DATA_SUFFIXES = (".parquet", ".csv", ".json", ".md", ".toml", ".txt", ".gz")
_MAX_ROWS = 2000

_CSS = """
body{font:14px/1.45 system-ui,-apple-system,"Segoe UI",sans-serif;margin:0 auto;max-width:1100px;padding:1em 1.5em;color:#222}
h1{font-size:1.5em;margin:.3em 0}h2{font-size:1.15em;border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
pre{background:#f6f8fa;padding:.7em;overflow:auto;max-height:26em;font-size:12px;border:1px solid #e3e3e3}
table{border-collapse:collapse;font-size:12px;margin:.5em 0}td,th{border:1px solid #ddd;padding:2px 6px;text-align:right}
th{background:#f0f0f0;cursor:pointer;user-select:none;position:sticky;top:0}th.asc:after{content:" \\25B2"}th.desc:after{content:" \\25BC"}
td.s,th.s{text-align:left}.scroll{max-height:32em;overflow:auto;border:1px solid #eee}
figure{margin:1em 0}figure img{max-width:100%;border:1px solid #eee}figcaption{font-size:12px;color:#555}
dl{display:grid;grid-template-columns:max-content auto;gap:2px 1em}dt{font-weight:600}dd{margin:0}
.note{color:#666;font-size:12px}
"""

_JS = """
(function(){
  function key(td){var t=td.getAttribute('data-v');if(t===null)t=td.textContent;var x=parseFloat(t);
    return isNaN(x)?{n:false,v:t}:{n:true,v:x};}
  function sortBy(table,col,desc){
    var body=table.tBodies[0];var rows=Array.prototype.slice.call(body.rows);
    rows.sort(function(a,b){var p=key(a.cells[col]),q=key(b.cells[col]);var r;
      if(p.n&&q.n){r=p.v-q.v;}else if(p.n){r=-1;}else if(q.n){r=1;}else{r=p.v<q.v?-1:(p.v>q.v?1:0);}
      return desc?-r:r;});
    rows.forEach(function(r){body.appendChild(r);});
    var ths=table.tHead.rows[0].cells;for(var i=0;i<ths.length;i++){ths[i].className=ths[i].className.replace(/ ?(asc|desc)/g,'');}
    ths[col].className+=(desc?' desc':' asc');table.setAttribute('data-sorted',(desc?'-':'')+ths[col].textContent);}
  function init(){
    var tables=document.querySelectorAll('table.sortable');
    tables.forEach(function(table){var ths=table.tHead.rows[0].cells;
      for(var i=0;i<ths.length;i++){(function(c){ths[c].addEventListener('click',function(){
        sortBy(table,c,/ asc/.test(ths[c].className));});})(i);}});
    var m=/sort=(-?)(.+)$/.exec(decodeURIComponent(window.location.hash||''));
    if(m&&tables.length){var ths=tables[0].tHead.rows[0].cells;
      for(var i=0;i<ths.length;i++){if(ths[i].textContent===m[2]){sortBy(tables[0],i,m[1]==='-');}}}
    var boxes=[];document.querySelectorAll('figure img').forEach(function(img){var r=img.getBoundingClientRect();
      boxes.push([Math.round(r.left+window.scrollX),Math.round(r.top+window.scrollY),Math.round(r.width),Math.round(r.height),img.complete&&img.naturalWidth>0]);});
    document.body.setAttribute('data-figure-boxes',JSON.stringify(boxes));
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


def _cell(v) -> tuple[str, str]:
    """(text, sort value) of a table cell."""
    import math

    if isinstance(v, bool):
        return str(v).lower(), "1" if v else "0"
    if isinstance(v, float):
        if math.isnan(v):
            return "", ""
        return f"{v:.4g}", repr(v)
    if isinstance(v, int):
        return str(v), str(v)
    return str(v), str(v)


def _table_html(df, caption: str) -> str:
    from pandas.api.types import is_bool_dtype, is_numeric_dtype

    numeric = [is_numeric_dtype(df[c]) and not is_bool_dtype(df[c]) for c in df.columns]
    head = "".join(f'<th class="{"n" if n else "s"}">{_esc(c)}</th>' for c, n in zip(df.columns, numeric))
    body = []
    for row in df.head(_MAX_ROWS).itertuples(index=False):
        cells = []
        for v, n in zip(row, numeric):
            v = v.item() if hasattr(v, "item") else v
            text, sv = _cell(v)
            cells.append(f'<td class="{"n" if n else "s"}" data-v="{_esc(sv)}">{_esc(text)}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    more = (f'<p class="note">first {_MAX_ROWS} of {len(df)} rows; the full table is in the data files below.</p>'
            if len(df) > _MAX_ROWS else "")
    return (f'<p class="note">{_esc(caption)} Click a column head to sort.</p><div class="scroll">'
            f'<table class="sortable" id="summary"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody>'
            f"</table></div>{more}")


def _summary(run: Path, manifest: Optional[dict]):
    """(DataFrame, caption) of the run's summary table, or (None, "")."""
    import pandas as pd

    if (run / "table.parquet").exists():
        from jaxtvfc.analysis import sweep_tables

        table, man = sweep_tables.load(run)
        agg = sweep_tables.aggregate(table, manifest=man)
        keep = [c for c in agg.columns if not (c.endswith("_std") or c.endswith("_ci_low") or c.endswith("_ci_high"))]
        return agg[keep], (f"Aggregate over draws of table.parquet ({len(table):,} runs): one row per variant, "
                           "the mean of each metric (jaxtvfc table gives std and confidence intervals).")
    csvs = sorted(run.glob("*.csv"))
    for pref in ("table1.csv", "metrics_mc.csv", "throughput.csv"):
        if (run / pref).exists():
            csvs = [run / pref] + [c for c in csvs if c.name != pref]
            break
    if csvs:
        return pd.read_csv(csvs[0]), f"{csvs[0].name}."
    return None, ""


def _figures(run: Path) -> list[Path]:
    figs = sorted(run.glob("*.png")) + sorted((run / "figures").glob("*.png"))
    return [f for f in figs if not f.name.startswith(".")]


def _data_files(run: Path) -> list[Path]:
    out = []
    for p in sorted(run.iterdir()):
        if p.is_file() and p.suffix in _DATA_SUFFIXES and not p.name.startswith(".") and p.name != "report.html":
            out.append(p)
    return out


def _provenance(manifest: Optional[dict], name: str) -> str:
    if not manifest:
        return '<p class="note">no manifest in this directory.</p>'
    m = manifest
    rows = []

    def add(k, v):
        if v not in (None, "", {}, []):
            rows.append(f"<dt>{_esc(k)}</dt><dd>{_esc(v)}</dd>")

    add("command", m.get("command") or ("sweep" if "spec_hash" in m else None))
    add("name", m.get("name"))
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
    for k in ("wall_s", "simulate_s", "wall_time_s"):
        if m.get(k) is not None:
            add(k.replace("_s", " [s]").replace("_", " "), m[k])
    add("seeds", m.get("seeds"))
    add("spec hash", m.get("spec_hash"))
    return (f"<dl>{''.join(rows)}</dl><details><summary>{_esc(name)} (full)</summary>"
            f"<pre>{_esc(json.dumps(m, indent=1, default=str))}</pre></details>")


def _spec(run: Path, manifest: Optional[dict]) -> str:
    parts = []
    for fname, title in (("spec.toml", "Spec as given (spec.toml)"), ("resolved.toml", "Resolved configuration (resolved.toml)")):
        p = run / fname
        if p.exists():
            parts.append(f"<h3>{_esc(title)}</h3><pre>{_esc(p.read_text())}</pre>")
    if not parts and manifest:
        shown = {k: manifest[k] for k in ("scenario", "config", "params", "command_line", "argv", "quick", "seeds",
                                          "groups") if k in manifest}
        if shown:
            parts.append(f"<h3>Configuration recorded in the manifest</h3><pre>{_esc(json.dumps(shown, indent=1, default=str))}</pre>")
    for fname in ("scenario.toml",):
        p = run / fname
        if p.exists():
            parts.append(f"<h3>{_esc(fname)}</h3><pre>{_esc(p.read_text())}</pre>")
    return "".join(parts) or '<p class="note">no spec or configuration file in this directory.</p>'


def build_html(run) -> str:
    """The report page of a run directory (see the module docstring), as text.

    Raises:
        OutputError: (field RUN_DIR) not a directory.
    """
    from jaxtvfc.io import OutputError

    run = Path(run)
    if not run.is_dir():
        raise OutputError(str(run), "not a run directory (expected a folder written by jaxtvfc sweep, "
                          "sensitivity, paper or run)")
    manifest, mname = _manifest(run)
    kind = _kind(run, manifest)
    title = (manifest or {}).get("name") or run.resolve().name
    sections = [f"<h1>{_esc(title)}</h1><p class=\"note\">jaxtvfc {_esc(kind)} report of the run directory "
                f"<code>{_esc(run.resolve().name)}</code>.</p>"]
    md = run / "REPORT.md"
    if md.exists():
        sections.append(f'<h2 id="report">Report</h2><details><summary>REPORT.md</summary><pre>{_esc(md.read_text())}'
                        "</pre></details>")
    sections.append(f'<h2 id="spec">Spec and configuration</h2>{_spec(run, manifest)}')
    sections.append(f'<h2 id="provenance">Provenance</h2>{_provenance(manifest, mname)}')
    df, caption = _summary(run, manifest)
    if df is not None:
        sections.append(f'<h2 id="summary">Summary</h2>{_table_html(df, caption)}')
    figs = _figures(run)
    if figs:
        items = []
        for f in figs:
            data = base64.b64encode(f.read_bytes()).decode("ascii")
            rel = f.relative_to(run).as_posix()
            pdf = f.with_suffix(".pdf")
            link = f' (<a href="{_esc(pdf.relative_to(run).as_posix())}">PDF</a>)' if pdf.exists() else ""
            items.append(f'<figure><img alt="{_esc(rel)}" src="data:image/png;base64,{data}">'
                         f"<figcaption>{_esc(rel)}{link}</figcaption></figure>")
        sections.append(f'<h2 id="figures">Figures ({len(figs)})</h2>' + "".join(items))
    else:
        sections.append('<h2 id="figures">Figures</h2><p class="note">no figures in this run directory '
                        "(draw some with jaxtvfc heatmap / plot line, then rerun jaxtvfc report).</p>")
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
