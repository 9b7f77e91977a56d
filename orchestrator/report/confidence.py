"""Bootstrap confidence in the report: the single-dataset table's intervals and rank probabilities.

The bootstrap itself (paired over benchmark images) is `orchestrator.stats`, which the budget strategies share.
"""
from __future__ import annotations

from orchestrator.report.tables import pick_baseline, rank_rows
from orchestrator.stats import Bootstrap, bootstrap, replicate_means  # noqa: F401  (the report's names for them)


def single_table_bootstrap(data, *, n_boot: int = 1000, seed: int = 0) -> Bootstrap:
    """The bootstrap the single-dataset table shows: its ranked rows in table order, and its baseline."""
    ranked = [s.row for s in rank_rows(data.of_kind("single"), data.benchmarks) if s.rank is not None]
    return bootstrap(ranked, data.benchmarks, n_boot=n_boot, seed=seed, baseline=pick_baseline(data))
