"""Reading stored results: an evaluation's headline value by the configured metric, the per-image values of
evaluations, and each training dataset's single run as a ranking candidate (measured here, or imported).

Below `current` (the current plan's results), `budget` and the report, which all read results through these.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
from sqlalchemy import select

from orchestrator.results.ranking import Candidate, over_replicates
from orchestrator.store import DONE, FAILED, ImageMetric


def headline(evaluation, metric: str) -> float | None:
    """An evaluation's value of `metric`, read from its stored metrics (the recorded headline as a fallback)."""
    value = (evaluation.metrics or {}).get(metric)
    if value is None and metric == evaluation.metric:
        value = evaluation.value
    return value


def image_values(store, metric_of: dict[int, str]) -> dict[int, dict[str, float]]:
    """{evaluation id: {image: value of its metric (NaN where unscored)}} for `metric_of` {evaluation id: metric}."""
    values: dict[int, dict[str, float]] = {i: {} for i in metric_of}
    ids = list(metric_of)
    with store.session() as s:
        for start in range(0, len(ids), 500):
            chunk = ids[start:start + 500]
            q = select(ImageMetric.evaluation_id, ImageMetric.image, ImageMetric.metrics).where(
                ImageMetric.evaluation_id.in_(chunk))
            for eid, image, metrics in s.execute(q):
                v = (metrics or {}).get(metric_of[eid])
                values[eid][image] = float(v) if v is not None else np.nan
    return values


def benchmark_lookup(config) -> dict[str, str]:
    """Every name a benchmark column may carry (id, dataset name, label; case-insensitive) → benchmark id."""
    out = {}
    for b in config.benchmarks:
        for alias in (b.benchmark, b.name, b.label):
            out[alias.lower()] = b.benchmark
    return out


def measured_candidates(store, config, planner, singles: Mapping[str, object]) -> list[Candidate]:
    """Each training dataset's single run as stored: its evaluations' headline values (read from their stored
    metrics by the metric each benchmark names now), or why it has none."""
    out = []
    for ds in config.train:
        node = singles[ds.name]
        evals = planner.evaluations(node)
        rows = {n.key: n for n in store.nodes([node.key] + [e.key for e in evals])}
        train_row = rows.get(node.key)
        error = None
        if train_row is None or train_row.state != DONE:
            state = train_row.state if train_row else "not planned"
            reason = (train_row.error or "").strip().splitlines()[0] if train_row and train_row.error else ""
            error = f"fine-tune {state}" + (f": {reason}" if reason else "")
        metrics: dict[str, float | None] = {}
        if error is None:
            stored = {e.node_key: e for e in store.evaluations(model_keys=[node.key])}
            for e in evals:
                row = rows.get(e.key)
                if row is not None and row.state == FAILED and error is None:
                    reason = (row.error or "").strip().splitlines()[0] if row.error else ""
                    error = f"evaluation on {e.spec['benchmark']} failed" + (f": {reason}" if reason else "")
                metrics[e.spec["benchmark"]] = headline(stored[e.key], e.spec["metric"]) if e.key in stored else None
        out.append(Candidate(dataset=ds.name, label=ds.label, node=node.key, metrics=metrics, error=error))
    return out


def replicate_candidates(store, config, planner, base, singles: Mapping[str, object]) -> list[Candidate]:
    """Each training dataset as the ranking sees it: with `replicates: N` >= 2 its headline values are the means
    over its N seed replicates (`ranking.over_replicates`; the planner's `replicates(base)` are replicates
    1..N-1), else its single run (`measured_candidates`)."""
    runs = [measured_candidates(store, config, planner, singles)]
    runs += [measured_candidates(store, config, planner, nodes) for _, nodes in planner.replicates(base)]
    return over_replicates(runs, [b.benchmark for b in config.benchmarks])


def imported_candidates(store, config) -> list[Candidate]:
    """Single-dataset rows imported from elsewhere (`orchestrate import`) for the configured training datasets."""
    names = {}
    for ds in config.train:
        names[ds.name.lower()] = ds
        names[ds.label.lower()] = ds
    columns = benchmark_lookup(config)
    out, seen = [], set()
    for row in store.imported():
        if row.kind != "single" or len(row.datasets) != 1:
            continue
        ds = names.get(str(row.datasets[0]).lower())
        if ds is None or ds.name in seen:
            continue
        seen.add(ds.name)
        metrics = {columns[k.lower()]: v for k, v in (row.metrics or {}).items() if k.lower() in columns}
        out.append(Candidate(dataset=ds.name, label=ds.label, node=None, metrics=metrics))
    return out
