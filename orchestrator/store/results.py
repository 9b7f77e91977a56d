"""Queries of the readers of results (export, report, ranking): evaluations with their per-image metrics and
predictions, dataset statistics, imported (published) results."""
from __future__ import annotations

import hashlib
import json
from typing import Iterable, Sequence

from sqlalchemy import select

from orchestrator.store.engine import StoreBase, finite, retrying
from orchestrator.store.schema import (DONE, DatasetStats, Evaluation, ExperimentNode, ImageMetric, ImportedResult,
                                       Node, Prediction)


def identity_of(name: str, kind: str, datasets: Sequence[str], source: str) -> str:
    """An imported row's identity: the hash of (name, kind, datasets, source)."""
    return hashlib.sha256(json.dumps([name, kind, list(datasets), source]).encode()).hexdigest()[:32]


class ResultQueries(StoreBase):
    @retrying
    def evaluations(self, model_keys: Iterable[str] | None = None) -> list[Evaluation]:
        with self.session() as s:
            q = select(Evaluation).join(Node, Node.key == Evaluation.node_key).where(Node.state == DONE)
            if model_keys is not None:
                q = q.where(Evaluation.model_key.in_(list(model_keys)))
            return list(s.scalars(q))

    @retrying
    def image_metrics(self, evaluation_id: int) -> list[ImageMetric]:
        with self.session() as s:
            return list(s.scalars(select(ImageMetric).where(ImageMetric.evaluation_id == evaluation_id)
                                  .order_by(ImageMetric.id)))

    @retrying
    def predictions(self, evaluation_id: int | None = None) -> list[Prediction]:
        with self.session() as s:
            q = select(Prediction)
            if evaluation_id is not None:
                q = q.where(Prediction.evaluation_id == evaluation_id)
            return list(s.scalars(q.order_by(Prediction.id)))

    @retrying
    def evaluation_values(self, experiment_id: int) -> list[tuple]:
        """(model key, benchmark, headline value) of every done evaluation of the experiment, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(Evaluation.model_key, Evaluation.benchmark, Evaluation.value)
                .join(Node, Node.key == Evaluation.node_key)
                .join(ExperimentNode, (ExperimentNode.node_key == Evaluation.node_key)
                      & (ExperimentNode.experiment_id == experiment_id))
                .where(Node.state == DONE)).all())

    @retrying
    def set_dataset_stats(self, experiment_id: int, dataset: str, stats: dict, fingerprint: str | None = None) -> None:
        with self.session() as s:
            row = s.scalar(select(DatasetStats).where(DatasetStats.experiment_id == experiment_id,
                                                      DatasetStats.dataset == dataset))
            if row is None:
                s.add(DatasetStats(experiment_id=experiment_id, dataset=dataset, stats=stats, fingerprint=fingerprint))
            else:
                row.stats, row.fingerprint = stats, fingerprint

    @retrying
    def dataset_stats(self, experiment_id: int) -> dict[str, dict]:
        with self.session() as s:
            return {r.dataset: r.stats for r in s.scalars(select(DatasetStats).where(
                DatasetStats.experiment_id == experiment_id))}

    @retrying
    def add_imported(self, rows: Iterable[dict]) -> int:
        """Store published/external results; a row already imported (same name, kind, datasets, source) is
        updated in place, so importing the same rows twice changes nothing. Returns the number of new rows.

        Each row: name, kind (baseline|single|mix|method), datasets (list), metrics ({benchmark: value}), source."""
        new = 0
        with self.session() as s:
            for r in rows:
                datasets = list(r.get("datasets") or [])
                source = str(r.get("source") or "")
                ident = identity_of(r["name"], r["kind"], datasets, source)
                metrics = {k: finite(v) for k, v in (r.get("metrics") or {}).items()}
                row = s.scalar(select(ImportedResult).where(ImportedResult.identity == ident))
                if row is None:
                    s.add(ImportedResult(identity=ident, name=r["name"], kind=r["kind"], datasets=datasets,
                                         metrics=metrics, source=source))
                    new += 1
                elif row.metrics != metrics:
                    row.metrics = metrics
        return new

    @retrying
    def imported(self) -> list[ImportedResult]:
        with self.session() as s:
            return list(s.scalars(select(ImportedResult).order_by(ImportedResult.id)))
