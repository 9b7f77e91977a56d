"""Write a whole report: every table in one format (one file each), the figures, and the index that holds them.

The only entry point the CLI needs: `write_report(data, out_dir, fmt)`. Bad input (nothing stored, a benchmark
without any result, an unknown format) raises `ReportError` before anything is written.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from stereo.errors import StereoError

from orchestrator.report import html, jsonout, latex, markdown
from orchestrator.report.budget_table import budget_table
from orchestrator.report.confidence import single_table_bootstrap
from orchestrator.report.curves import curves_table, learning_curves
from orchestrator.report.frontier import frontier_caption, frontier_table
from orchestrator.report.datasets_table import datasets_table
from orchestrator.report.model import ReportData
from orchestrator.report.table import Table
from orchestrator.report.tables import group_tables, methods_table, mix_table, single_table, strategy_table

FORMATS = ("latex", "markdown", "json", "html")
_SUFFIX = {"latex": ".tex", "markdown": ".md", "json": ".json"}
_INDEX = {"latex": "report.tex", "markdown": "report.md", "json": "report.json", "html": "report.html"}


class ReportError(StereoError):
    """The store cannot give the report that was asked for (empty, a benchmark without results, bad format)."""


@dataclass
class ReportFiles:
    index: Path
    tables: list[Path] = field(default_factory=list)
    figures: list[Path] = field(default_factory=list)


def check(data: ReportData, fmt: str, runs: list[str] | None = None) -> None:
    """Refuse a report that would be empty, would show a column with no value at all, or was asked for
    qualitative runs that have no stored predictions."""
    if fmt not in FORMATS:
        raise ReportError(f"unknown report format {fmt!r}; choose one of {', '.join(FORMATS)}")
    if not data.rows:
        raise ReportError(f"experiment {data.experiment!r}: the store holds no results yet "
                          "(run `orchestrate rank`, or `orchestrate import FILE.csv`)")
    if not data.benchmarks:
        raise ReportError(f"experiment {data.experiment!r}: no benchmarks are configured")
    empty = [b for b in data.benchmarks if all(r.value(b) is None for r in data.rows)]
    if empty:
        raise ReportError(f"experiment {data.experiment!r}: no result on benchmark(s) {', '.join(empty)}; "
                          "evaluate them, or leave them out with --benchmarks")
    predicted = sorted({p.row for p in data.predictions})
    unknown = [r for r in runs or [] if r not in predicted]
    if unknown:
        raise ReportError(f"no stored predictions for run(s) {', '.join(unknown)} "
                          f"(runs with predictions: {', '.join(predicted) or 'none'})")


def build_tables(data: ReportData, *, ci: bool = False, n_boot: int = 1000, seed: int = 0) -> list[Table]:
    """Every table the data can fill, in the paper's order."""
    confidence = single_table_bootstrap(data, n_boot=n_boot, seed=seed) if ci else None
    tables = [datasets_table(data), single_table(data, confidence), mix_table(data), methods_table(data),
              strategy_table(data), *group_tables(data), curves_table(data), budget_table(data),
              frontier_table(data)]
    return [t for t in tables if t is not None]


def build_figures(data: ReportData, out_dir: Path, formats: tuple[str, ...],
                  runs: list[str] | None = None) -> list[tuple[Path, str]]:
    """(path, caption) of every figure file the data can draw (matplotlib is imported here, only when needed)."""
    from orchestrator.report import figures

    out = []
    fig_dir = out_dir / "figures"
    for paths, caption in (
            (figures.disparity_histograms(data.datasets, fig_dir / "disparity_histograms", formats),
             "Disparity distribution of each dataset (percentage of valid pixels per disparity)"),
            (figures.mix_curve(data, fig_dir / "mix_curve", formats),
             "Zero-shot error of MIX_k against k, per benchmark and the mean"),
            (figures.qualitative_grid(data, fig_dir / "qualitative", formats, runs=runs),
             "Left image and colour-mapped predicted disparity of selected runs"),
            (learning_curves(data, fig_dir / "learning_curves", formats),
             "Learning curves: zero-shot error against training iterations, per benchmark and the mean "
             "(legend in the final ranking's order)"),
            (figures.frontier(data, fig_dir / "frontier", formats),
             frontier_caption(data.frontier) if data.frontier else "")):
        out += [(p, caption) for p in paths]
    return out


def write_report(data: ReportData, out_dir, fmt: str = "markdown", *, ci: bool = False, n_boot: int = 1000,
                 seed: int = 0, with_figures: bool = True, runs: list[str] | None = None) -> ReportFiles:
    """Render `data` into `out_dir` in `fmt`; returns the paths written (index, tables, figures).

    "html" writes one self-contained page (report.html: tables, figures inlined, the nodes behind the numbers)."""
    check(data, fmt, runs if with_figures else None)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tables = build_tables(data, ci=ci, n_boot=n_boot, seed=seed)
    title = data.title
    if fmt == "html":
        with tempfile.TemporaryDirectory(prefix="report-figures-") as tmp:   # inlined, then gone
            figs = build_figures(data, Path(tmp), ("png",), runs) if with_figures else []
            page = html.render_document(title, data, tables, figs)
        files = ReportFiles(index=out_dir / _INDEX[fmt])
        files.index.write_text(page, encoding="utf-8")
        return files
    formats = {"latex": ("pdf", "png"), "markdown": ("png",), "json": ("png",)}[fmt]
    figs = build_figures(data, out_dir, formats, runs) if with_figures else []
    files = ReportFiles(index=out_dir / _INDEX[fmt], figures=[p for p, _ in figs])
    rendered = []
    for t in tables:
        path = out_dir / (t.key + _SUFFIX[fmt])
        if fmt == "latex":
            text = latex.render_table(t)
        elif fmt == "markdown":
            text = markdown.render_table(t)
        else:
            text = json.dumps(jsonout.render_table(t), indent=1, ensure_ascii=False) + "\n"
        path.write_text(text, encoding="utf-8")
        files.tables.append(path)
        rendered.append((path.name, text))
    rel = [(p.relative_to(out_dir).as_posix(), c) for p, c in figs]
    if fmt == "latex":
        index = latex.render_document(title, [p.stem for p in files.tables],
                                      [(p, c) for p, c in rel if p.endswith(".pdf")])
    elif fmt == "markdown":
        index = markdown.render_document(title, rendered, [(p, c) for p, c in rel if p.endswith(".png")])
    else:
        index = json.dumps({"experiment": data.experiment, "protocol": data.protocol,
                            "benchmarks": data.benchmarks, "tables": [p.name for p in files.tables],
                            "figures": [p for p, _ in rel]}, indent=1) + "\n"
    files.index.write_text(index, encoding="utf-8")
    return files
