"""HTML spelling of a report: one self-contained page (styles, script and figures inline; nothing fetched).

Another renderer of the same `Table`s as LaTeX and Markdown: the decisions (order, best, colours) are the
tables'; this module only spells them. On top, every table sorts by any column (click a header: ascending,
then descending; missing values last), and every number that a node produced carries its origin: hovering
shows run, node key, benchmark, metric and protocol, and the number links to the node's entry in the
"Nodes" section at the end (imported numbers link to their row there, with their source).
"""
from __future__ import annotations

import base64
import re
from html import escape
from pathlib import Path

from orchestrator.report.model import ReportData
from orchestrator.report.table import MISSING, Cell, Origin, Row, Table

_ALIGN = {"l": "left", "r": "right", "c": "center"}

STYLE = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:2rem auto;max-width:76rem;
 padding:0 1rem;color:#1b1b1b;line-height:1.4}
h1{font-size:1.5rem}h2{font-size:1.15rem;margin-top:2.2rem}
nav ul{columns:2;padding-left:1.2rem}
table{border-collapse:collapse;margin:.6rem 0;font-size:.9rem;font-variant-numeric:tabular-nums}
caption{caption-side:top;text-align:left;font-weight:600;padding:.3rem 0}
th,td{padding:.25rem .55rem;border-bottom:1px solid #ddd}
thead th{border-bottom:2px solid #444;cursor:pointer;user-select:none;white-space:nowrap}
thead th[aria-sort=ascending]::after{content:" \\25B2";font-size:.7em}
thead th[aria-sort=descending]::after{content:" \\25BC";font-size:.7em}
tr.rule td,tr.rule th{border-top:2px solid #444}
tr.heading th{text-align:left;font-style:italic;background:#f4f4f4}
td.better{color:#0a7d2c}td.worse{color:#b3261e}td.delta{color:#b3261e}
td a{color:inherit;text-decoration:none;border-bottom:1px dotted #888}
td .ci{color:#666;font-size:.8em}
.notes{font-size:.85rem;color:#444;margin:.2rem 0 1rem}
figure{margin:1rem 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:.85rem;color:#444}
dl.node{margin:.4rem 0 1rem;padding:.4rem .8rem;border-left:3px solid #bbb}
dl.node:target{border-left-color:#0a58ca;background:#eef4ff}
dl.node dt{font-weight:600;display:inline}dl.node dd{display:inline;margin:0 1.2rem 0 .3rem}
code{font-size:.85em}
"""

# Sorting: each tbody sorts on its own (a heading row stays first); data-sort holds the unrounded value.
SCRIPT = """
(function () {
  function key(cell) {
    if (!cell) return null;
    var v = cell.getAttribute('data-sort');
    if (v === null || v === '') return null;
    var n = Number(v);
    return isNaN(n) ? v.toLowerCase() : n;
  }
  function compare(a, b, dir) {
    if (a === null && b === null) return 0;
    if (a === null) return 1;
    if (b === null) return -1;
    if (typeof a === 'number' && typeof b === 'number') return dir * (a - b);
    return dir * String(a).localeCompare(String(b));
  }
  document.querySelectorAll('table.sortable').forEach(function (table) {
    table.querySelectorAll('thead th').forEach(function (th, col) {
      th.setAttribute('aria-sort', 'none');
      th.setAttribute('title', 'sort by ' + th.textContent);
      th.addEventListener('click', function () {
        var dir = th.getAttribute('aria-sort') === 'ascending' ? -1 : 1;
        table.querySelectorAll('thead th').forEach(function (o) { o.setAttribute('aria-sort', 'none'); });
        th.setAttribute('aria-sort', dir === 1 ? 'ascending' : 'descending');
        table.querySelectorAll('tbody').forEach(function (body) {
          var rows = Array.prototype.slice.call(body.rows);
          var fixed = rows.filter(function (r) { return r.classList.contains('heading'); });
          var moving = rows.filter(function (r) { return !r.classList.contains('heading'); });
          moving.forEach(function (r, i) { r.dataset.order = i; });
          moving.sort(function (a, b) {
            return compare(key(a.cells[col]), key(b.cells[col]), dir) || (a.dataset.order - b.dataset.order);
          });
          fixed.concat(moving).forEach(function (r) { body.appendChild(r); });
        });
      });
    });
  });
})();
"""


def node_id(origin: Origin) -> str:
    """The anchor of an origin's entry in the Nodes section (a node key, or the imported row's name)."""
    ident = origin.node if origin.node else "imported-" + origin.run
    return "node-" + re.sub(r"[^A-Za-z0-9_-]", "-", ident)


def _cell_text(c: Cell) -> str:
    if c.delta is not None:
        return f"{'↓' if c.delta <= 0 else '↑'} {Cell(value=abs(c.delta)).number()}"
    if c.value is not None:
        return c.number()
    if c.text is not None:
        return c.text
    return MISSING


def _sort_key(c: Cell) -> str:
    if c.delta is not None:
        return repr(float(c.delta))
    if c.value is not None:
        return repr(float(c.value))
    return c.text if c.text not in (None, MISSING, "") else ""


def origin_title(o: Origin, data: ReportData) -> str:
    """What the tooltip of a number says: run, node, benchmark and metric (or the mean), protocol."""
    parts = [f"run {o.run}"]
    parts.append(f"node {o.node}" if o.node else f"imported ({o.source})" if o.source else "no node")
    if o.benchmark is None:
        parts.append("mean over " + ", ".join(data.label(b) for b in data.benchmarks))
    else:
        metric = data.metrics.get(o.benchmark)
        parts.append(f"benchmark {data.label(o.benchmark)}" + (f" ({metric})" if metric else ""))
    if o.iteration is not None:
        parts.append(f"at iteration {o.iteration}")
    parts.append(f"protocol {data.protocol}")
    return " · ".join(parts)


def render_cell(c: Cell, align: str, data: ReportData) -> str:
    classes = [c.color] if c.color else []
    if c.delta is not None:
        classes.append("delta")
    inner = escape(_cell_text(c))
    if c.bold and not c.missing:
        inner = f"<strong>{inner}</strong>"
    if c.underline and not c.missing:
        inner = f"<u>{inner}</u>"
    if c.origin is not None and (c.value is not None):
        inner = f'<a href="#{node_id(c.origin)}">{inner}</a>'
    if c.interval is not None:
        lo, hi = c.interval
        inner += f' <span class="ci">[{Cell(value=lo, digits=c.digits).number()}, {Cell(value=hi, digits=c.digits).number()}]</span>'
    if c.mark:
        inner += escape(c.mark)
    attrs = [f'data-sort="{escape(_sort_key(c))}"', f'style="text-align:{_ALIGN.get(align, "left")}"']
    if classes:
        attrs.append(f'class="{" ".join(classes)}"')
    if c.origin is not None and c.value is not None:
        attrs.append(f'title="{escape(origin_title(c.origin, data))}"')
    return f"<td {' '.join(attrs)}>{inner}</td>"


def render_table(table: Table, data: ReportData) -> str:
    """A sortable <table> with its caption, and the notes (with a legend of the colours) below it."""
    n = len(table.columns)
    head = "".join(f'<th scope="col" style="text-align:{_ALIGN.get(a, "left")}">{escape(h)}</th>'
                   for h, a in zip(table.columns, table.align))
    bodies: list[list[str]] = [[]]
    for row in table.rows:
        if row.kind == "heading" and bodies[-1]:
            bodies.append([])
        bodies[-1].append(_render_row(row, table, n, data))
    out = [f'<table class="sortable" id="table-{escape(table.key)}" data-key="{escape(table.key)}">',
           f"<caption>{escape(table.caption)}</caption>", f"<thead><tr>{head}</tr></thead>"]
    out += ["<tbody>" + "".join(rows) + "</tbody>" for rows in bodies if rows]
    out.append("</table>")
    notes = []
    if table.color_reference:
        notes.append(f"Green: lower than the baseline {table.color_reference}; red: not lower.")
    notes += table.notes
    if notes:
        out.append('<div class="notes">' + "<br>".join(escape(x) for x in notes) + "</div>")
    return "\n".join(out)


def _render_row(row: Row, table: Table, n: int, data: ReportData) -> str:
    classes = [row.kind] if row.kind != "data" else []
    if row.rule_before:
        classes.append("rule")
    cls = f' class="{" ".join(classes)}"' if classes else ""
    if row.kind == "heading":
        return f'<tr{cls}><th colspan="{n}">{escape(_cell_text(row.cells[0]))}</th></tr>'
    cells = list(row.cells) + [Cell(text="")] * (n - len(row.cells))
    return f"<tr{cls}>" + "".join(render_cell(c, a, data) for c, a in zip(cells, table.align)) + "</tr>"


def _origins(tables: list[Table]) -> dict[str, list[Origin]]:
    """Every origin shown, grouped by anchor, in first-seen order."""
    out: dict[str, list[Origin]] = {}
    for t in tables:
        for row in t.rows:
            for c in row.cells:
                if c.origin is not None and c.value is not None:
                    out.setdefault(node_id(c.origin), []).append(c.origin)
    return out


def render_nodes(tables: list[Table], data: ReportData) -> str:
    """The Nodes section: one entry per node (or imported row) whose numbers the tables show."""
    rows_by_node = {r.node: r for r in [*data.rows, *data.model_runs] if r.node}
    rows_by_name = {r.name: r for r in data.rows}
    entries = []
    for anchor, origins in _origins(tables).items():
        o = origins[0]
        row = rows_by_node.get(o.node) if o.node else rows_by_name.get(o.run)
        fields = [("run", o.run)]
        if o.node:
            fields.append(("key", o.node))
        if row is not None:
            fields.append(("kind", row.kind + (" (imported)" if row.imported else "")))
            if row.model:
                fields.append(("model", row.model))
            if row.datasets:
                fields.append(("datasets", ", ".join(row.datasets)))
        if o.iteration is not None:
            fields.append(("evaluated at iteration", str(o.iteration)))
        if o.source:
            fields.append(("source", o.source))
        fields.append(("protocol", data.protocol))
        shown = sorted({data.label(x.benchmark) for x in origins if x.benchmark is not None})
        if shown:
            fields.append(("benchmarks shown", ", ".join(shown)))
        body = "".join(f"<dt>{escape(k)}</dt><dd>{'<code>' + escape(v) + '</code>' if k == 'key' else escape(v)}</dd>"
                       for k, v in fields)
        entries.append(f'<dl class="node" id="{anchor}">{body}</dl>')
    return "\n".join(entries)


def figure_html(path: Path, caption: str) -> str:
    """A PNG inline as base64 (the page stays one file)."""
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return (f'<figure><img alt="{escape(caption)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>")


def render_document(title: str, data: ReportData, tables: list[Table], figures: list[tuple[Path, str]]) -> str:
    """The whole page: title, contents, every table, every figure (PNG paths, inlined), the Nodes section."""
    toc = [(f"table-{t.key}", t.caption) for t in tables] + \
          [(f"figure-{i}", caption) for i, (_, caption) in enumerate(figures)] + [("nodes", "Nodes")]
    parts = [
        "<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        # nothing may be fetched: no network, no external files, inline styles/scripts/images only
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
        "style-src 'unsafe-inline'; script-src 'unsafe-inline'\">",
        f"<title>{escape(title)}</title>", f"<style>{STYLE}</style>", "</head>", "<body>",
        f"<h1>{escape(title)}</h1>",
        "<p>Click a column header to sort by it. Hover a number to see the node that produced it; "
        "follow it to the node's entry.</p>",
        "<nav><ul>" + "".join(f'<li><a href="#{a}">{escape(c)}</a></li>' for a, c in toc) + "</ul></nav>",
    ]
    for t in tables:
        parts += [f'<section id="section-{escape(t.key)}">', render_table(t, data), "</section>"]
    if figures:
        parts.append('<section id="figures"><h2>Figures</h2>')
        for i, (path, caption) in enumerate(figures):
            parts.append(f'<div id="figure-{i}">{figure_html(path, caption)}</div>')
        parts.append("</section>")
    parts += ['<section id="nodes"><h2>Nodes</h2>',
              "<p>The runs behind the numbers above: each trained model's node key (its stored result's "
              "identity), what it was trained on, and the evaluation protocol.</p>",
              render_nodes(tables, data), "</section>", f"<script>{SCRIPT}</script>", "</body>", "</html>"]
    return "\n".join(parts) + "\n"
