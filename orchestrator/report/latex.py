"""LaTeX spelling of a `Table` (booktabs rules, alternating grey rows, OliveGreen/red, \\checkmark) and the
standalone document that includes every table and figure.

The document needs only the packages of `REQUIRED_STY` (Debian/Ubuntu: texlive-latex-recommended,
texlive-latex-extra, texlive-fonts-recommended); Latin Modern (T1) is used when installed (Debian: lmodern, only
recommended by TeX Live), Computer Modern otherwise, where `\\_` is the typewriter font's underscore glyph (the
OT1 default draws a rule, which a PDF's text would lose). Glyph-to-Unicode maps are switched on so that the
PDF's text (pdftotext, copy and paste) keeps the numbers, dashes and ligatures."""
from __future__ import annotations

from orchestrator.report.table import MISSING, Cell, Table

PREAMBLE = r"""\documentclass{article}
\IfFileExists{lmodern.sty}{\usepackage[T1]{fontenc}\usepackage{lmodern}}%
  {\DeclareRobustCommand{\_}{{\fontfamily{cmtt}\selectfont\char95}}}
\usepackage[utf8]{inputenc}
\ifdefined\pdfgentounicode\input{glyphtounicode}\pdfgentounicode=1\fi
\usepackage[margin=2cm]{geometry}
\usepackage{booktabs}
\usepackage[dvipsnames]{xcolor}
\usepackage{colortbl}
\usepackage{amssymb}
\usepackage{graphicx}
"""
#: The LaTeX packages the standalone document loads (checked by the test that compiles it).
REQUIRED_STY = ("inputenc.sty", "geometry.sty", "booktabs.sty", "xcolor.sty", "colortbl.sty", "amssymb.sty",
                "graphicx.sty", "glyphtounicode.tex")

_SYMBOLS = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_", "{": r"\{",
    "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}", "<": r"\textless{}", ">": r"\textgreater{}",
    "→": r"$\rightarrow$", "✓": r"\checkmark{}", "—": "---", "–": "--", "×": r"$\times$", "†": r"$^\dagger$",
    "↓": r"$\downarrow$", "↑": r"$\uparrow$", "≈": r"$\approx$", "±": r"$\pm$",
}
_MARKS = {"*": r"$^{*}$", "†": r"$^\dagger$", "≈": r"$^{\approx}$"}
_COLORS = {"better": "OliveGreen", "worse": "red"}
ROW_SHADE = r"\rowcolor{gray!10}"
#: Tables with more columns than this are shrunk to the text width when they would overflow it.
WIDE = 8


def escape(text: str) -> str:
    """Plain (Unicode) text as LaTeX source: specials escaped, the table symbols mapped to their macros."""
    return "".join(_SYMBOLS.get(ch, ch) for ch in text)


def cell(c: Cell) -> str:
    """One cell: value or text, then bold/underline, colour, interval and mark."""
    if c.delta is not None:
        size = Cell(value=abs(c.delta)).number()
        return f"${{\\color{{red}}\\downarrow {size}}}$" if c.delta <= 0 else f"$\\uparrow {size}$"
    if c.value is not None:
        out = c.number()
    elif c.text is not None:
        out = escape(c.text)
    else:
        return escape(MISSING)
    if c.bold:
        out = f"\\textbf{{{out}}}"
    if c.underline:
        out = f"\\underline{{{out}}}"
    if c.color:
        out = f"\\textcolor{{{_COLORS[c.color]}}}{{{out}}}"
    if c.interval is not None:
        lo, hi = c.interval
        out += f" {{\\scriptsize [{Cell(value=lo, digits=c.digits).number()}, {Cell(value=hi, digits=c.digits).number()}]}}"
    if c.mark:
        out += "".join(_MARKS.get(m, escape(m)) for m in c.mark)
    return out


def _notes(table: Table) -> list[str]:
    notes = []
    if table.color_reference:
        notes.append(f"\\textcolor{{OliveGreen}}{{Green}}: lower than the baseline {escape(table.color_reference)}; "
                     "\\textcolor{red}{red}: not lower.")
    return notes + [escape(n) for n in table.notes]


def render_table(table: Table) -> str:
    """A `table` float with caption, label and a booktabs tabular; notes in small type under it."""
    n = len(table.columns)
    lines = [r"\begin{table}[htbp]", r"\centering", f"\\caption{{{escape(table.caption)}}}",
             f"\\label{{tab:{table.key}}}"]
    wide = n > WIDE
    if wide:
        lines.append(r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%")
    lines += [f"\\begin{{tabular}}{{{table.align}}}", r"\toprule",
              " & ".join(escape(h) for h in table.columns) + r" \\", r"\midrule"]
    shade = False
    for row in table.rows:
        if row.rule_before and row is not table.rows[0]:
            lines.append(r"\midrule")
        if row.kind == "heading":
            lines.append(f"\\multicolumn{{{n}}}{{l}}{{\\textit{{{cell(row.cells[0])}}}}} \\\\")
            shade = False
            continue
        prefix = ROW_SHADE + " " if shade and row.kind == "data" else ""
        if row.kind == "data":
            shade = not shade
        lines.append(prefix + " & ".join(cell(c) for c in row.cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    if wide:
        lines.append("}")
    notes = _notes(table)
    if notes:
        lines.append(r"\par\smallskip{\footnotesize " + r"\par ".join(notes) + r"\par}")
    lines.append(r"\end{table}")
    return "\n".join(lines) + "\n"


def render_document(title: str, table_files: list[str], figures: list[tuple[str, str]]) -> str:
    """The standalone index: the preamble, every table by `\\input`, every figure (PDF) with its caption."""
    body = [PREAMBLE, r"\begin{document}", f"\\section*{{{escape(title)}}}"]
    body += [f"\\input{{{name}}}" for name in table_files]
    for path, caption in figures:
        body += [r"\begin{figure}[htbp]", r"\centering", f"\\includegraphics[width=\\linewidth]{{{path}}}",
                 f"\\caption{{{escape(caption)}}}", r"\end{figure}"]
    body.append(r"\end{document}")
    return "\n".join(body) + "\n"
