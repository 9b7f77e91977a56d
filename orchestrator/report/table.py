"""A format-neutral table: cells know their value and style, renderers (LaTeX, Markdown, JSON) only spell them.

Keeping the decisions (ordering, colours, best and second best, ranks) here means the three output formats can
never disagree about which number is bold.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from decimal import ROUND_HALF_UP, Decimal

MISSING = "–"  # an absent value: never rendered as a zero
TICK = "✓"
NO = "—"  # a metadata flag that is false (the paper's dash)


@dataclass(frozen=True)
class Origin:
    """Where a number comes from, for renderers that can show it (HTML): the run (a result row's name), its
    node key when measured, the benchmark (None: the mean over the benchmarks), the source of an imported row,
    and the training iteration of a learning-curve point."""

    run: str
    node: str | None = None
    benchmark: str | None = None
    source: str | None = None
    iteration: int | None = None


@dataclass
class Cell:
    """One table cell. A number (`value`, rendered with two decimals) or a text; styles are flags.

    color: "better" (lower than the baseline: green) or "worse" (red). delta: a change rendered as a red
    arrow and magnitude. interval: a (low, high) confidence interval shown after the value. mark: a suffix
    such as "*" (imported) or "≈" (rank not separable from the next). origin: the run/node behind the number.
    """

    value: float | None = None
    text: str | None = None
    bold: bool = False
    underline: bool = False
    color: str | None = None
    delta: float | None = None
    interval: tuple[float, float] | None = None
    mark: str = ""
    digits: int = 2
    origin: Origin | None = None

    @property
    def missing(self) -> bool:
        return self.value is None and self.text is None and self.delta is None

    def number(self) -> str:
        """The value rounded for display (the only rounding anywhere)."""
        return fmt(self.value, self.digits)


@dataclass
class Row:
    """A table row. kind: "data", "heading" (one text spanning the table) or "delta" (a row of changes)."""

    cells: list[Cell]
    kind: str = "data"
    rule_before: bool = False


@dataclass
class Table:
    """A table with its file key, caption, column headers and alignment (l/c/r per column), rows and notes."""

    key: str
    caption: str
    columns: list[str]
    align: str
    rows: list[Row] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    color_reference: str | None = None  # the row "better"/"worse" colours compare against (for legends)


def fmt(value: float | None, digits: int = 2) -> str:
    """Round once, for display, half away from zero on the shortest decimal form (5.005 -> 5.01, as a reader
    rounds by hand); None renders as the missing mark. No "-0.00"."""
    if value is None:
        return MISSING
    text = f"{Decimal(repr(float(value))).quantize(Decimal(1).scaleb(-digits), rounding=ROUND_HALF_UP):f}"
    if text.startswith("-") and float(text) == 0:
        text = text[1:]
    return text


def text_cell(text: str | None, **kw) -> Cell:
    return Cell(text=text, **kw)


def flag_cell(value) -> Cell:
    """A metadata tick: ✓ for true, — for false, the missing mark when unknown."""
    if value is None:
        return Cell()
    return Cell(text=TICK if bool(value) else NO)


def mark_best(cells: list[Cell], *, second: bool = True) -> None:
    """Bold the lowest displayed value of a column and underline the second lowest.

    Compared on the rounded values a reader sees, so equal-looking numbers get equal styles (ties share it).
    """
    shown = sorted({float(c.number()) for c in cells if c.value is not None})
    if not shown:
        return
    for c in cells:
        if c.value is None:
            continue
        v = float(c.number())
        if v == shown[0]:
            c.bold = True
        elif second and len(shown) > 1 and v == shown[1]:
            c.underline = True
