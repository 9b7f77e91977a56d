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
