"""Reports: the paper's tables and figures, rendered from the store only (never trains or evaluates).

Layers, each one concern: `model` (the plain `ReportData` a report shows) ← `load` (filled from the store);
`tables` / `datasets_table` (format-neutral `table.Table`s: ordering, ranks, colours, best/second) →
`latex` / `markdown` / `jsonout` / `html` (spelling only; html: one self-contained page); `figures` (matplotlib);
`confidence` (the single-dataset table's bootstrap, over `orchestrator.stats`); `imported` (CSV of published
results); `render.write_report` ties them together for the CLI.
"""
from orchestrator.report.model import DatasetInfo, Prediction, ReportData, ResultRow, RowGroup

__all__ = ["DatasetInfo", "Prediction", "ReportData", "ResultRow", "RowGroup", "ReportError", "write_report",
           "load_report_data"]


def __getattr__(name: str):
    """`write_report`, `ReportError` and `load_report_data` on first use: they pull in matplotlib and the
    store's schema, which importing the data model should not."""
    if name in ("write_report", "ReportError"):
        from orchestrator.report import render
        return getattr(render, name)
    if name == "load_report_data":
        from orchestrator.report.load import load_report_data
        return load_report_data
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
