"""The datasets summary table: descriptive columns from the configuration, measurable ones from the data.

Resolution, disparity range, average/median disparity and "dense" come from the stored `datasets stats` of each
dataset (falling back to the configured `resolution`, `range`, `average`/`median`, `dense` when no stats were
stored); the rest from its metadata.
"""
from __future__ import annotations

import re
from collections import Counter

from orchestrator.report.model import DatasetInfo, ReportData
from orchestrator.report.table import MISSING, NO, TICK, Cell, Row, Table, flag_cell, text_cell

#: Ground truth counts as dense when at least this share of the pixels has a value.
DENSE_SHARE = 0.97

FLAG_COLUMNS = [("In", "indoor"), ("Out", "outdoor"), ("Dy", "dynamic"), ("Video", "video")]


def _resolution(stats: dict) -> str | None:
    counts = Counter({k: int(v) for k, v in (stats.get("resolutions") or {}).items()})
    if not counts:
        return None
    if len(counts) == 1:
        w, h = next(iter(counts)).lower().split("x")
        return f"{w}×{h}"
    pixels = sum(int(w) * int(h) * n for (w, h), n in
                 ((k.lower().split("x"), n) for k, n in counts.items())) / sum(counts.values())
    return f"~{pixels / 1e6:.1f} Mpx"


def _total_pixels(stats: dict) -> int:
    total = 0
    for k, n in (stats.get("resolutions") or {}).items():
        w, h = k.lower().split("x")
        total += int(w) * int(h) * int(n)
    return total


def measured(info: DatasetInfo) -> dict[str, str | bool | None]:
    """The measurable columns of one dataset: resolution, range, ave/med (text) and dense (flag)."""
    stats = info.stats or {}
    meta = info.meta
    disp = stats.get("disparity") or {}
    out: dict[str, str | bool | None] = {
        "resolution": _resolution(stats) if stats else None,
        "range": (f"{disp['min']:.0f}–{disp['max']:.0f}"
                  if disp.get("min") is not None and disp.get("max") is not None else None),
        "ave_med": (f"{disp['mean']:.1f}/{disp['median']:.0f}"
                    if disp.get("mean") is not None and disp.get("median") is not None else None),
        "dense": None,
    }
    total = _total_pixels(stats) if stats else 0
    if total and stats.get("valid_pixels") is not None:
        out["dense"] = stats["valid_pixels"] / total >= DENSE_SHARE
    configured = {
        "resolution": re.sub(r"(\d)\s*x\s*(\d)", r"\1×\2", str(meta["resolution"])) if meta.get("resolution") else None,
        "range": re.sub(r"(\d)\s*-\s*(\d)", r"\1–\2", str(meta["range"])) if meta.get("range") else None,
        "ave_med": (f"{meta['average']}/{meta['median']}"
                    if meta.get("average") is not None and meta.get("median") is not None else None),
        "dense": meta.get("dense"),
    }
    for key, value in configured.items():
        if out[key] is None:
            out[key] = value
    return out


def _text(value) -> Cell:
    if value is None or value in ("", "-"):  # "-": unknown, as the configuration spells it
        return Cell()
    if isinstance(value, bool):
        return text_cell(TICK if value else NO)
    return text_cell(str(value))


def datasets_table(data: ReportData) -> Table | None:
    """One row per dataset (training sets first, benchmarks marked "(test)")."""
    if not data.datasets:
        return None
    columns = ["Dataset", "Venue", *[h for h, _ in FLAG_COLUMNS], "Dense", "W", "Acc.", "Div.", "Type",
               "Resolution", "Baseline", "FL", "Range", "Ave./Med."]
    caption = "Datasets: metadata from the configuration, measured columns from the data"
    if data.standins:
        caption = ("Datasets: procedural STAND-INS, not the real datasets (metadata: the real dataset each stands in "
                   "for; measured columns: the stand-in)")
    table = Table("datasets", caption, columns, "l" + "l" + "c" * 6 + "l" * 8)
    order = sorted(data.datasets, key=lambda d: d.role == "benchmark")
    for info in order:
        m = info.meta
        got = measured(info)
        name = info.name + (" (test)" if info.role == "benchmark" else "")
        if info.label and info.label != info.name:
            name += f" [{info.label}]"
        if info.standin_for:
            name += f" (stand-in for {info.standin_for})"
        cells = [text_cell(name), _text(m.get("venue") or m.get("year")),
                 *[flag_cell(m.get(key)) for _, key in FLAG_COLUMNS],
                 flag_cell(got["dense"]) if isinstance(got["dense"], bool) or got["dense"] is None
                 else _text(got["dense"]),
                 flag_cell(m.get("weather")), _text(m.get("accuracy")), _text(m.get("diversity")),
                 _text(m.get("type")), _text(got["resolution"]), _text(m.get("baseline")),
                 _text(m.get("focal_length")), _text(got["range"]), _text(got["ave_med"])]
        table.rows.append(Row(cells))
    table.notes.append(f"Resolution, range, Ave./Med. (disparity, px) and Dense (GT on at least "
                       f"{DENSE_SHARE:.0%} of the pixels) are measured from the data; {MISSING}: unknown.")
    if data.standins:
        table.notes.append(f"{len(data.standins)} of the {len(data.datasets)} datasets are stand-ins rendered on this "
                           f"machine by `orchestrate demo` (procedural scenes whose disparity statistics follow the "
                           f"real datasets'): no number here says anything about the real datasets.")
    return table
