"""The paper's ranking rule: P_i = mean of the headline metrics on every benchmark; ascending; ties by name.

A dataset whose fine-tune or any of its evaluations failed (or has no result) is not ranked: it is reported
as a failure with its reason, so a broken run never silently lands at the bottom of the table.

With seed replicates (`replicates: N`) a dataset's value on each benchmark is the mean over its N fine-tunes
(`over_replicates`), and P_i the mean of those; a dataset any of whose replicates failed is not ranked.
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
    replicates: tuple["Candidate", ...] = ()   # its seed replicates (replicate 0 first) when there are several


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
                "metrics": values, **_replicate_fields(c, benchmarks)}
               for i, (mean, name, c, values) in enumerate(scored)]
    return entries, failures


def _replicate_fields(c: Candidate, benchmarks: Sequence[str]) -> dict:
    """An entry's seed replicates: each one's node, mean and metrics, and the spread (min, max) of their means."""
    if len(c.replicates) < 2:
        return {}
    runs = [{"replicate": r, "node": run.node, "mean": mean_of(run.metrics, benchmarks),
             "metrics": {b: float(run.metrics[b]) for b in benchmarks}} for r, run in enumerate(c.replicates)]
    means = [run["mean"] for run in runs]
    return {"replicates": runs, "spread": [min(means), max(means)]}


def replicate_metrics(runs: Sequence[Mapping[str, float | None]], benchmarks: Sequence[str]) -> dict[str, float | None]:
    """{benchmark: the mean over the seed replicates' values} (None where any replicate has none)."""
    out: dict[str, float | None] = {}
    for b in benchmarks:
        values = [r.get(b) for r in runs]
        out[b] = sum(float(v) for v in values) / len(values) if values and all(_usable(v) for v in values) else None
    return out


def over_replicates(runs: Sequence[Sequence[Candidate]], benchmarks: Sequence[str]) -> list[Candidate]:
    """Each dataset's candidate over its seed replicates: `runs[r]` are replicate r's candidates (one per dataset,
    the same datasets in each); the metrics are the replicates' means, the node replicate 0's, and the error the
    first replicate's that failed (named). One replicate: its candidates as they are."""
    if len(runs) < 2:
        return list(runs[0]) if runs else []
    out = []
    for i, first in enumerate(runs[0]):
        reps = tuple(r[i] for r in runs)
        error = next((f"replicate {r}: {c.error}" if r else c.error for r, c in enumerate(reps) if c.error), None)
        out.append(Candidate(dataset=first.dataset, label=first.label, node=first.node, error=error, replicates=reps,
                             metrics=replicate_metrics([c.metrics for c in reps], benchmarks)))
    return out


def mean_of(metrics: Mapping[str, float | None], benchmarks: Sequence[str]) -> float | None:
    """The mean over `benchmarks`, or None when any is missing (a partial mean would mislead)."""
    if not benchmarks or not all(_usable(metrics.get(b)) for b in benchmarks):
        return None
    return sum(float(metrics[b]) for b in benchmarks) / len(benchmarks)
