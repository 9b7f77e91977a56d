"""The paper's ranking rule: P_i = mean of the headline metrics on every benchmark; ascending; ties by name.

A dataset whose fine-tune or any of its evaluations failed (or has no result) is not ranked: it is reported
as a failure with its reason, so a broken run never silently lands at the bottom of the table.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence


@dataclass(frozen=True)
class Candidate:
    """One training dataset's single-run results: headline value per benchmark (None: missing), or an error."""

    dataset: str
    label: str = ""
    node: str | None = None
    metrics: Mapping[str, float | None] = field(default_factory=dict)
    error: str | None = None


def _usable(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def rank(candidates: Sequence[Candidate], benchmarks: Sequence[str]) -> tuple[list[dict], list[dict]]:
    """(entries, failures). entries: [{"rank", "dataset", "label", "node", "mean", "metrics"}] best first;
    failures: [{"dataset", "label", "node", "reason"}] in the given order."""
    scored, failures = [], []
    for c in candidates:
        if c.error:
            failures.append({"dataset": c.dataset, "label": c.label or c.dataset, "node": c.node, "reason": c.error})
            continue
        missing = [b for b in benchmarks if not _usable(c.metrics.get(b))]
        if missing:
            failures.append({"dataset": c.dataset, "label": c.label or c.dataset, "node": c.node,
                             "reason": f"no result on {', '.join(missing)}"})
            continue
        values = {b: float(c.metrics[b]) for b in benchmarks}
        scored.append((sum(values.values()) / len(benchmarks), c.dataset, c, values))
    scored.sort(key=lambda t: (t[0], t[1]))
    entries = [{"rank": i + 1, "dataset": name, "label": c.label or name, "node": c.node, "mean": mean,
                "metrics": values} for i, (mean, name, c, values) in enumerate(scored)]
    return entries, failures


def mean_of(metrics: Mapping[str, float | None], benchmarks: Sequence[str]) -> float | None:
    """The mean over `benchmarks`, or None when any is missing (a partial mean would mislead)."""
    if not benchmarks or not all(_usable(metrics.get(b)) for b in benchmarks):
        return None
    return sum(float(metrics[b]) for b in benchmarks) / len(benchmarks)


# ------------------------------------------------------------------------------------------------ from the store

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
    from orchestrator.results.current import headline
    from orchestrator.store import DONE, FAILED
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
