"""JSON spelling of a `Table`: every cell with its unrounded value, its display text and its styles, so a
script can re-style the tables without re-deriving which number is best."""
from __future__ import annotations

from orchestrator.report.table import MISSING, Cell, Table


def cell(c: Cell) -> dict:
    out: dict = {"text": (c.number() if c.value is not None else c.text if c.text is not None
                          else f"{'↓' if c.delta <= 0 else '↑'} {Cell(value=abs(c.delta)).number()}"
                          if c.delta is not None else MISSING) + c.mark,
                 "value": c.value if c.value is not None else c.delta}
    for flag in ("bold", "underline"):
        if getattr(c, flag):
            out[flag] = True
    if c.color:
        out["color"] = c.color
    if c.delta is not None:
        out["delta"] = True
    if c.interval is not None:
        out["interval"] = list(c.interval)
    if c.mark:
        out["mark"] = c.mark
    return out


def render_table(table: Table) -> dict:
    return {"key": table.key, "caption": table.caption, "columns": table.columns,
            "rows": [{"kind": r.kind, "cells": [cell(c) for c in r.cells]} for r in table.rows],
            "notes": table.notes, "color_reference": table.color_reference}
