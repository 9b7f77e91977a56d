"""The plain data a report is rendered from.

`ReportData` is filled from the store by `orchestrator.report.load`, or by hand in tests: the renderers never
touch the database, so every table can be checked against a small hand-made example.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from orchestrator.stats import finite

#: Short column labels of the paper for the four benchmarks; other benchmark ids are shown as they are.
BENCHMARK_LABELS = {"kitti12": "K12", "kitti15": "K15", "middlebury": "Midd", "eth3d": "E3D"}

#: Kinds a result row may have. Imported rows keep their own kind and carry `imported=True`.
ROW_KINDS = ("baseline", "single", "mix", "custom", "method")


@dataclass
class ResultRow:
    """One trained model's (or one published method's) headline metric per benchmark.

    `metrics[b]` is None (or absent) where benchmark b has no result. `per_image[b]` holds the headline metric
    of every image of benchmark b, aligned with `ReportData.images[b]` (NaN where the image was not scored).
    """

    name: str
    kind: str
    datasets: list[str] = field(default_factory=list)
    metrics: dict[str, float | None] = field(default_factory=dict)
    k: int | None = None
    imported: bool = False
    source: str | None = None
    node: str | None = None
    model: str | None = None
    rank: int | None = None            # the stored ranking's rank (single runs of the current plan)
    per_image: dict[str, np.ndarray] = field(default_factory=dict)
    # seed replicates (`replicates: N` >= 2), replicate 0 first: one row per fine-tune; `metrics` are then their
    # means (`orchestrator.results.ranking.replicate_metrics`) and the bootstrap resamples them (`stats`)
    replicates: list["ResultRow"] = field(default_factory=list)

    def replicate_spread(self, benchmarks: list[str]) -> tuple[float, float] | None:
        """(min, max) of the seed replicates' means, or None without replicates (or with one incomplete)."""
        means = [r.mean(benchmarks) for r in self.replicates]
        if len(means) < 2 or any(m is None for m in means):
            return None
        return min(means), max(means)

    def value(self, benchmark: str) -> float | None:
        """The unrounded metric, or None when missing or not finite."""
        return finite(self.metrics.get(benchmark))

    def mean(self, benchmarks: list[str]) -> float | None:
        """Mean over `benchmarks` of the unrounded values; None unless every benchmark has a value."""
        values = [self.value(b) for b in benchmarks]
        if not values or any(v is None for v in values):
            return None
        return math.fsum(values) / len(values)


@dataclass
class DatasetInfo:
    """A dataset as the report describes it: name, short label, role, configured metadata, measured stats.

    `meta` holds the descriptive fields of the configuration (venue, indoor, outdoor, dynamic, video, dense,
    weather, accuracy, diversity, type, baseline, focal_length, group...). `stats` is the JSON object of
    `orchestrate datasets stats --json` (resolutions, valid_pixels, disparity, histogram), or None.
    """

    name: str
    label: str | None = None
    role: str = "train"  # train | benchmark | pretrain
    meta: dict[str, Any] = field(default_factory=dict)
    stats: dict[str, Any] | None = None

    @property
    def standin_for(self) -> str | None:
        """The real dataset this one is a procedural stand-in for (the demo's corpus), or None."""
        value = self.meta.get("standin_for")
        return str(value) if value else None

    @property
    def short(self) -> str:
        return self.label or self.name


@dataclass
class RowGroup:
    """A generic table over some runs (pseudo-stereo sources, ablations): title, rows, extra metadata columns.

    `columns` are `(header, meta key)` pairs read from the metadata of each row's first dataset.
    """

    key: str
    title: str
    rows: list[ResultRow]
    columns: list[tuple[str, str]] = field(default_factory=list)


@dataclass
class Prediction:
    """A stored prediction file of one run on one benchmark image (for the qualitative figure)."""

    row: str
    benchmark: str
    image: str
    path: Path


@dataclass
class ReportData:
    """Everything one report shows. `benchmarks` gives the column order; `rows` the experiment's measured and
    imported rows; `model_runs` the baseline and mix runs of every model in the store (other experiments too),
    for the per-model strategy table (empty: `rows` are used)."""

    experiment: str
    protocol: str
    benchmarks: list[str]
    rows: list[ResultRow] = field(default_factory=list)
    datasets: list[DatasetInfo] = field(default_factory=list)
    model_runs: list[ResultRow] = field(default_factory=list)  # baseline and mix runs of every model in the store
    baseline_label: str = "SF"
    model_groups: dict[str, str] = field(default_factory=dict)
    groups: list[RowGroup] = field(default_factory=list)
    images: dict[str, list[str]] = field(default_factory=dict)
    predictions: list[Prediction] = field(default_factory=list)
    left_images: dict[tuple[str, str], Path] = field(default_factory=dict)
    # (benchmark, image) -> (disparity, valid) of the first predicted images, for the qualitative figure
    ground_truth: dict[tuple[str, str], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    curves: list = field(default_factory=list)       # orchestrator.report.curves.Curve, final-ranking order
    budget: dict | None = None                       # the latest halving ranking (orchestrator.report.budget_table)
    frontier: dict | None = None                     # strategies replayed on the curves (orchestrator.report.frontier)
    ranking: str | None = None         # which stored ranking the single table's ranks are ("#3, measured, ...")
    mix_ranking: str | None = None     # which ranking snapshot the mixes were built from
    metrics: dict[str, str] = field(default_factory=dict)   # benchmark -> headline metric name shown
    noise_ceiling: dict | None = None  # the ranking's `orchestrator.stats.noise_ceiling` (seed replicates)

    def label(self, benchmark: str) -> str:
        return BENCHMARK_LABELS.get(benchmark, benchmark)

    @property
    def standins(self) -> list[DatasetInfo]:
        """The datasets that are procedural stand-ins (the demo's), not real data: the report says so."""
        return [d for d in self.datasets if d.standin_for]

    @property
    def title(self) -> str:
        """The report's title; a report on stand-in data says so in it."""
        title = f"Experiment {self.experiment} (protocol {self.protocol})"
        if self.standins:
            title += " on procedural STAND-INS, not the real datasets"
        return title

    def dataset(self, name: str) -> DatasetInfo | None:
        for d in self.datasets:
            if d.name == name:
                return d
        return None

    def short(self, name: str) -> str:
        """The short label of a dataset (FSD, SC, ...), or its name when none is configured."""
        d = self.dataset(name)
        return d.short if d is not None else name

    def of_kind(self, kind: str, *, imported: bool | None = None) -> list[ResultRow]:
        return [r for r in self.rows if r.kind == kind and (imported is None or r.imported == imported)]

    def ranking_model(self) -> str | None:
        """The model the single-dataset runs (the ranking) belong to, when the experiment measured several
        models; None with one model (then every row is its)."""
        models = self.models()
        if len(models) < 2:
            return None
        ranked = self.models(self.of_kind("single"))
        return ranked[0] if len(ranked) == 1 else models[0]

    def of_ranking_model(self, rows: list[ResultRow]) -> list[ResultRow]:
        """`rows` of the ranking model (imported rows kept); all of them with one model. Tables and figures
        that show one model's rows (baseline, single runs, the mix curve) use it."""
        model = self.ranking_model()
        return rows if model is None else [r for r in rows if r.imported or r.model == model]

    def models(self, rows: list[ResultRow] | None = None) -> list[str]:
        """The models of measured runs (of `rows`, default this experiment's), in first-seen order."""
        seen: list[str] = []
        for r in self.rows if rows is None else rows:
            if not r.imported and r.model and r.model not in seen:
                seen.append(r.model)
        return seen
