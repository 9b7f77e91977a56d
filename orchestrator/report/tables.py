"""The paper's result tables built from a `ReportData`: single-dataset cross-domain, mixes, methods, strategy
per model, and generic groups of runs. Each builder returns a format-neutral `Table` (or None when the store
holds nothing it could show).
"""
from __future__ import annotations

from dataclasses import dataclass

from orchestrator.report.model import ReportData, ResultRow
from orchestrator.report.table import MISSING, Cell, Origin, Row, Table, fmt, flag_cell, mark_best, text_cell

IMPORTED_MARK = "*"
STRATEGY_MARK = "†"
NOT_SEPARABLE_MARK = "≈"


@dataclass
class RankedRow:
    row: ResultRow
    mean: float | None
    rank: int | None


def rank_rows(rows: list[ResultRow], benchmarks: list[str]) -> list[RankedRow]:
    """Rows by mean ascending (ties by name); rows without a complete mean come last, unranked. When rows carry
    the stored ranking's ranks (`ResultRow.rank`), those are the ranks and the order; the others follow unranked."""
    if any(r.rank is not None for r in rows):
        stored = sorted((r for r in rows if r.rank is not None), key=lambda r: r.rank)
        rest = sorted((r for r in rows if r.rank is None), key=lambda r: r.name)
        return [RankedRow(r, r.mean(benchmarks), r.rank) for r in stored] + \
            [RankedRow(r, r.mean(benchmarks), None) for r in rest]
    scored = [RankedRow(r, r.mean(benchmarks), None) for r in rows]
    complete = sorted((s for s in scored if s.mean is not None), key=lambda s: (s.mean, s.row.name))
    for i, s in enumerate(complete):
        s.rank = i + 1
    partial = sorted((s for s in scored if s.mean is None), key=lambda s: s.row.name)
    return complete + partial


def pick_baseline(data: ReportData, model: str | None = None) -> ResultRow | None:
    """The baseline row: a measured one (of `model` when given, else of the ranking model) before an imported one."""
    rows = data.of_kind("baseline")
    rows = data.of_ranking_model(rows) if model is None else [r for r in rows if r.model == model or r.imported]
    rows.sort(key=lambda r: r.imported)
    return rows[0] if rows else None


def _imported_note(rows: list[ResultRow]) -> list[str]:
    sources = sorted({r.source or "an external source" for r in rows if r.imported})
    if not sources:
        return []
    return [f"{IMPORTED_MARK} imported results ({'; '.join(sources)}), not measured by this experiment."]


def _metric_cells(row: ResultRow, benchmarks: list[str]) -> list[Cell]:
    def origin(b):
        return Origin(row.name, row.node, b, (row.source or "an external source") if row.imported else None)
    return [Cell(value=row.value(b), origin=origin(b)) for b in benchmarks] + \
        [Cell(value=row.mean(benchmarks), origin=origin(None))]


def _name(text: str, row: ResultRow) -> Cell:
    return text_cell(text, mark=IMPORTED_MARK if row.imported else "")


def _style_columns(rows: list[Row], first: int, count: int, *, second: bool = True) -> None:
    for j in range(first, first + count):
        mark_best([r.cells[j] for r in rows if r.kind == "data"], second=second)


def single_table(data: ReportData, confidence=None) -> Table | None:
    """Baseline first, then every single-dataset run (measured or imported) by rank, Mean and Rank columns.

    Values lower than the baseline's are "better" (green), the others "worse" (red); per column the best is
    bold and the second underlined, the baseline excluded. With `confidence` (a `confidence.Bootstrap` over the
    ranked rows, in table order) the Mean shows its 95 % interval, a P(rank) column is added and ranks the
    data cannot separate from the next one are flagged.
    """
    bench = data.benchmarks
    singles = data.of_kind("single")
    baseline = pick_baseline(data)
    if not singles and baseline is None:
        return None
    ranked = rank_rows(singles, bench)
    columns = ["Training data", *[data.label(b) for b in bench], "Mean", "Rank"]
    if confidence is not None:
        columns.append("P(rank)")
    seeds = max((len(r.replicates) for r in singles), default=0)
    if seeds > 1:
        columns.append("Seeds min–max")
    table = Table("single", "Zero-shot cross-domain error of single-dataset fine-tunes "
                  f"(protocol {data.protocol}; lower is better)", columns, "l" + "r" * (len(columns) - 1))
    base_values = [baseline.value(b) for b in bench] + [baseline.mean(bench)] if baseline else None
    if baseline is not None:
        cells = [_name(data.baseline_label, baseline), *_metric_cells(baseline, bench), Cell(text=MISSING)]
        if confidence is not None:
            cells[len(bench) + 1].interval = confidence.baseline_interval
            cells.append(Cell(text=MISSING))
        if seeds > 1:
            cells.append(Cell(text=MISSING))
        table.rows.append(Row(cells))
    body: list[Row] = []
    for i, s in enumerate(ranked):
        dataset = s.row.datasets[0] if s.row.datasets else s.row.name
        cells = [_name(f"{data.baseline_label}→{dataset}", s.row), *_metric_cells(s.row, bench),
                 Cell(text=str(s.rank) if s.rank else None)]
        if base_values is not None:
            for cell, ref in zip(cells[1:len(bench) + 2], base_values):
                if cell.value is not None and ref is not None:
                    cell.color = "better" if float(cell.number()) < float(fmt(ref)) else "worse"
        if confidence is not None:
            if s.rank is not None:
                cells[len(bench) + 1].interval = confidence.mean_interval[i]
                cells.append(Cell(value=confidence.rank_probability[i]))
                if not confidence.separable_from_next(i):
                    cells[len(bench) + 2].mark = NOT_SEPARABLE_MARK
            else:
                cells.append(Cell())
        if seeds > 1:
            spread = s.row.replicate_spread(bench)
            cells.append(Cell(text=f"{fmt(spread[0])}–{fmt(spread[1])}" if spread else None))
        body.append(Row(cells, rule_before=(i == 0 and baseline is not None)))
    _style_columns(body, 1, len(bench) + 1)
    table.rows.extend(body)
    if base_values is not None and body:
        table.color_reference = data.baseline_label
    table.notes.append("Bold: best, underlined: second best per column (baseline excluded).")
    if data.ranking:
        table.notes.append(f"Ranks of ranking snapshot {data.ranking}.")
    table.notes += _imported_note(singles + ([baseline] if baseline else []))
    if seeds > 1:
        table.notes.append(f"Each fine-tune trained {seeds} times with derived seeds: values are the means over "
                           "the seed replicates; Seeds min–max: the lowest and highest replicate mean.")
        if data.noise_ceiling:
            nc = data.noise_ceiling
            table.notes.append(f"Noise ceiling (agreement of the rankings of disjoint halves of the replicates, "
                               f"{nc['splits']} split{'s' if nc['splits'] != 1 else ''}): Kendall's tau "
                               f"{fmt(nc['kendall_tau'])}, top-{nc['top_k']} agreement {fmt(nc['top_k_agreement'])}.")
    if confidence is not None:
        what = ("the seed replicates (drawn with replacement per dataset) and, within them, the images: both "
                "sources of noise, training and test" if seeds > 1 else "the images")
        table.notes.append(f"Mean [95 % bootstrap interval, {confidence.n_boot} resamples of {what}]; "
                           f"P(rank): share of resamples keeping the row's rank; {NOT_SEPARABLE_MARK}: "
                           "the data cannot separate this rank from the next one. Rows without per-image "
                           "metrics (imported) count as exact.")
    return table


def mix_table(data: ReportData) -> Table | None:
    """MIX 1..K: a check-mark column per dataset (in the order the mixes add them: the ranking), then the
    benchmarks and Mean; the best value per column bold. Mixes of several models: grouped per model, named
    `MIX k (model)`."""
    models = data.models(data.of_kind("mix"))
    models.sort(key=lambda m: m != data.ranking_model())  # the ranking model's mixes first
    rank_of = {m: i for i, m in enumerate(models)}
    mixes = sorted(data.of_kind("mix"), key=lambda r: (rank_of.get(r.model, 0), r.k or len(r.datasets), r.imported,
                                                        r.name))
    if not mixes:
        return None
    bench = data.benchmarks
    order: list[str] = []
    for r in mixes:
        order += [d for d in r.datasets if d not in order]
    columns = ["Mix", *[data.short(d) for d in order], *[data.label(b) for b in bench], "Mean"]
    table = Table("mix", "Cumulative mixes of the top-ranked labelled datasets", columns,
                  "l" + "c" * len(order) + "r" * (len(bench) + 1))
    for r in mixes:
        k = r.k or len(r.datasets)
        ticks = [Cell(text="✓") if d in r.datasets else Cell(text="") for d in order]
        name = f"MIX {k}" + (f" ({r.model})" if len(models) > 1 and not r.imported else "")
        table.rows.append(Row([_name(name, r), *ticks, *_metric_cells(r, bench)]))
    _style_columns(table.rows, 1 + len(order), len(bench) + 1, second=False)
    if data.mix_ranking:
        table.notes.append(f"Mixes built from ranking snapshot {data.mix_ranking}.")
    seeds = max((len(r.replicates) for r in mixes), default=0)
    if seeds > 1:
        table.notes.append(f"Each mix trained {seeds} times with derived seeds: values are the means over the seed "
                           "replicates.")
    table.notes += _imported_note(mixes)
    return table


def _best(rows: list[ResultRow], bench: list[str]) -> ResultRow | None:
    scored = [r for r in rank_rows(rows, bench) if r.rank is not None]
    return scored[0].row if scored else None


def _measured_label(row: ResultRow, data: ReportData) -> str:
    model = row.model or "this model"
    if row.kind == "baseline":
        return f"{model} ({data.baseline_label})"
    if row.kind == "mix":
        return f"{model} + MIX {row.k or len(row.datasets)} (ours)"
    return f"{model} + {'+'.join(data.short(d) for d in row.datasets) or row.name} (ours)"


def methods_table(data: ReportData) -> Table | None:
    """Published methods (imported) beside this experiment's baseline and best run per model; best bold."""
    bench = data.benchmarks
    imported = [r for r in data.rows if r.imported and r.kind in ("method", "baseline")]
    measured: list[ResultRow] = []
    for model in data.models() or [None]:
        mine = [r for r in data.rows if not r.imported and (model is None or r.model == model)]
        base = [r for r in mine if r.kind == "baseline"]
        best = _best([r for r in mine if r.kind == "mix"], bench) or _best(
            [r for r in mine if r.kind == "single"], bench)
        measured += base[:1] + ([best] if best else [])
    if not imported and not measured:
        return None
    columns = ["Method", *[data.label(b) for b in bench], "Mean"]
    table = Table("methods", "Comparison with other methods (zero-shot)", columns, "l" + "r" * (len(bench) + 1))
    for r in imported:
        table.rows.append(Row([_name(r.name, r), *_metric_cells(r, bench)]))
    for i, r in enumerate(measured):
        table.rows.append(Row([text_cell(_measured_label(r, data)), *_metric_cells(r, bench)],
                              rule_before=(i == 0 and bool(imported))))
    _style_columns(table.rows, 1, len(bench) + 1, second=False)
    table.notes += _imported_note(imported)
    return table


def strategy_table(data: ReportData) -> Table | None:
    """Per model: its baseline, the model trained with the strategy (its best mix, †) and a row of deltas.

    Only when the store holds measured runs of more than one model."""
    bench = data.benchmarks
    runs = data.model_runs or data.rows
    models = data.models(runs)
    models.sort(key=lambda m: m != data.ranking_model())  # the ranking model first
    if len(models) < 2:
        return None
    columns = ["Model", *[data.label(b) for b in bench], "Mean"]
    table = Table("strategy", "Effect of the training strategy per model", columns, "l" + "r" * (len(bench) + 1))
    for model in models:
        mine = [r for r in runs if not r.imported and r.model == model]
        base = next((r for r in mine if r.kind == "baseline"), None)
        best = _best([r for r in mine if r.kind == "mix"], bench)
        if base is None or best is None:
            continue
        table.rows.append(Row([text_cell(data.model_groups.get(model, model))], kind="heading", rule_before=True))
        table.rows.append(Row([text_cell(model), *_metric_cells(base, bench)]))
        table.rows.append(Row([text_cell(model, mark=STRATEGY_MARK), *_metric_cells(best, bench)]))
        deltas = []
        for before, after in zip(_metric_cells(base, bench), _metric_cells(best, bench)):
            if before.value is None or after.value is None:
                deltas.append(Cell())
            else:
                deltas.append(Cell(delta=after.value - before.value))
        table.rows.append(Row([text_cell("")] + deltas, kind="delta"))
    if not table.rows:
        return None
    table.notes.append(f"{STRATEGY_MARK} fine-tuned from the {data.baseline_label} model on its best mix; "
                       "↓ the reduction of the error.")
    return table


def _meta_cell(value) -> Cell:
    if isinstance(value, bool) or value is None:
        return flag_cell(value)
    return text_cell(str(value))


def group_tables(data: ReportData) -> list[Table]:
    """One generic table per `RowGroup` (pseudo-stereo sources, ablations): metadata columns, the benchmarks
    and Mean; best bold, second underlined."""
    bench = data.benchmarks
    tables = []
    for group in data.groups:
        if not group.rows:
            continue
        columns = ["Run", *[h for h, _ in group.columns], *[data.label(b) for b in bench], "Mean"]
        table = Table(f"group-{group.key}", group.title, columns,
                      "l" + "c" * len(group.columns) + "r" * (len(bench) + 1))
        for r in group.rows:
            info = data.dataset(r.datasets[0]) if r.datasets else None
            meta = [_meta_cell((info.meta if info else {}).get(key)) for _, key in group.columns]
            table.rows.append(Row([_name(r.name, r), *meta, *_metric_cells(r, bench)]))
        _style_columns(table.rows, 1 + len(group.columns), len(bench) + 1)
        table.notes += _imported_note(group.rows)
        tables.append(table)
    return tables
