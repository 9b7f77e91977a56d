"""GitHub-Markdown spelling of a `Table`, and the index page that holds every table and figure.

GitHub tables have no colours, so the comparison with the baseline is spelled with two text marks after the
value: ▾ lower than the baseline (green in the LaTeX), ▴ not lower (red). Bold is `**x**`, underline `<u>x</u>`.
Every row has exactly the header's number of cells.
"""
from __future__ import annotations

from orchestrator.report.table import MISSING, Cell, Table

BETTER = "▾"
WORSE = "▴"
_COLOR_MARK = {"better": BETTER, "worse": WORSE}
_ALIGN = {"l": ":---", "r": "---:", "c": ":---:"}


def escape(text: str) -> str:
    """Text safe inside a table cell: pipes, asterisks and angle brackets escaped."""
    return (text.replace("\\", "\\\\").replace("|", "\\|").replace("*", "\\*")
            .replace("<", "&lt;").replace(">", "&gt;"))


def cell(c: Cell) -> str:
    if c.delta is not None:
        arrow = "↓" if c.delta <= 0 else "↑"
        return f"{arrow} {Cell(value=abs(c.delta)).number()}"
    if c.value is not None:
        out = c.number()
    elif c.text is not None:
        out = escape(c.text)
    else:
        return MISSING
    if c.bold and out:
        out = f"**{out}**"
    if c.underline and out:
        out = f"<u>{out}</u>"
    if c.color:
        out += _COLOR_MARK[c.color]
    if c.interval is not None:
        lo, hi = c.interval
        out += f" [{Cell(value=lo, digits=c.digits).number()}, {Cell(value=hi, digits=c.digits).number()}]"
    if c.mark:
        out += escape(c.mark)
    return out


def _line(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def render_table(table: Table) -> str:
    """Caption line, the table, then its notes (a legend of the marks first)."""
    n = len(table.columns)
    lines = [f"**Table: {escape(table.caption)}**", "", _line([escape(h) for h in table.columns]),
             "|" + "|".join(_ALIGN[a] for a in table.align) + "|"]
    for row in table.rows:
        if row.kind == "heading":
            cells = [f"*{cell(row.cells[0])}*"] + [""] * (n - 1)
        else:
            cells = [cell(c) for c in row.cells] + [""] * (n - len(row.cells))
        lines.append(_line(cells))
    notes = []
    if table.color_reference:
        notes.append(f"{BETTER} lower than the baseline {escape(table.color_reference)} (green in the LaTeX), "
                     f"{WORSE} not lower (red).")
    notes += [escape(n) for n in table.notes]
    if notes:
        lines.append("")
        lines += [f"{note}  " for note in notes[:-1]] + [notes[-1]]
    return "\n".join(lines) + "\n"


def render_document(title: str, tables: list[tuple[str, str]], figures: list[tuple[str, str]]) -> str:
    """The index page: every table's Markdown (with a link to its own file), then the figures embedded."""
    out = [f"# {title}", ""]
    for name, text in tables:
        out += [text, f"([{name}]({name}))", ""]
    for path, caption in figures:
        out += [f"![{caption}]({path})", "", f"*{caption}*", ""]
    return "\n".join(out).rstrip() + "\n"
