"""The markup of the report page (host side): its style sheet and script, HTML escaping, REPORT.md
rendered as HTML, embedded PNG figures sized in inches, sortable cell values, the claim verdicts
of a REPORT.md table. :mod:`jaxtvfc.views.report` assembles the page from these.

The script (:data:`JS`) sorts a table on a click of its head (``#sort=COLUMN`` / ``#sort=-COLUMN``
on load; list values element-wise), shows the columns the reader ticks, and on load sets
``data-ready="1"`` on ``<body>``, the figures' bounding boxes and whether each image decoded in
``data-figure-boxes`` and every table container's overflow (``scrollWidth - clientWidth``) in
``data-table-overflow`` (JSON), which the browser test reads back with ``--dump-dom``.
"""

from __future__ import annotations

import base64
import html
import json
import re
from pathlib import Path
from typing import Any, Optional

__all__ = ["CSS", "JS", "embed_md_images", "esc", "figure_html", "markdown", "md_alts", "natural", "png_size_in",
           "sort_value", "verdicts"]

CSS = """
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


JS = """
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


def esc(x: Any) -> str:
    return html.escape(str(x), quote=True)


def natural(text: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", text)]


def png_size_in(data: bytes) -> Optional[tuple[float, float]]:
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


def md_alts(md: str) -> dict[str, str]:
    """Image file -> its alt text in REPORT.md (``![alt](file.png)``)."""
    return {Path(src).name: alt for alt, src in re.findall(r"!\[([^\]]*)\]\(([^)\s]+\.png)\)", md)}


def figure_html(data: bytes, caption: str, alt: str, link: str = "") -> str:
    size = png_size_in(data)
    style = f' style="width:{size[0]:.2f}in"' if size else ""
    b64 = base64.b64encode(data).decode("ascii")
    return (f'<figure><img alt="{esc(alt)}"{style} src="data:image/png;base64,{b64}">'
            f"<figcaption>{esc(caption)}{link}</figcaption></figure>")


def markdown(text: str) -> str:
    """REPORT.md as HTML: markdown-it-py (CommonMark + tables) where installed, else a small
    converter (headings, paragraphs, lists, pipe tables, fenced and indented code, inline code,
    emphasis, links)."""
    try:
        from markdown_it import MarkdownIt
    except ImportError:  # pragma: no cover - markdown-it-py comes with the dev tools
        return _mini_markdown(text)
    return MarkdownIt("commonmark", {"html": False}).enable("table").render(text)


def _inline(s: str) -> str:
    s = esc(s)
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
            out.append("<pre><code>" + esc("\n".join(lines[i + 1:j])) + "</code></pre>")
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
            out.append("<pre><code>" + esc("\n".join(x[4:] for x in lines[i:j]).rstrip()) + "</code></pre>")
            i = j
            continue
        elif not ln.strip():
            flush()
        else:
            para.append(ln.strip())
        i += 1
    flush()
    return "\n".join(out)


def embed_md_images(rendered: str) -> str:
    """Images REPORT.md references are shown in the Figures section (captioned, sized): in the
    rendered report they become links to the file."""
    def sub(m):
        tag = m.group(0)
        src = re.search(r'src="([^"]*)"', tag)
        alt = re.search(r'alt="([^"]*)"', tag)
        target = src.group(1) if src else ""
        return f'<a href="{target}">[figure: {(alt.group(1) if alt else "") or target}]</a>'

    return re.sub(r"<img[^>]*>", sub, rendered)


def sort_value(v) -> str:
    import math

    from jaxtvfc.views.rows import as_vector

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


def verdicts(md: str) -> str:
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
