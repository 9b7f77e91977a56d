"""Queries of the ranking rules: ranking snapshots of an experiment, newest first."""
from __future__ import annotations

import time

from sqlalchemy import select

from orchestrator.store.engine import StoreBase, retrying
from orchestrator.store.schema import Ranking


class RankingQueries(StoreBase):
    @retrying
    def add_ranking(self, experiment_id: int, entries: list, failures: list, source: str = "measured",
                    basis: dict | None = None) -> int:
        """Store a ranking snapshot; `basis` records per benchmark the metric and protocol it ranked by, and the
        fine-tune nodes it ranked. An unchanged repeat (entries, failures and basis) of the newest ranking of this
        source and kind (full, or budgeted: `basis["strategy"]`) returns that one's id and stores nothing, also
        where rankings of the other kind came between: a full `rank` after a halving one stores no second copy of
        the full ranking. (Which ranking counts is chosen by kind first, then newest: `results.current`.)"""
        kind = _kind(basis)
        with self.session() as s:
            same = s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc()))
            last = next((r for r in same if _kind(r.basis) == kind), None)
            if last is not None and last.entries == entries and last.failures == failures and last.basis == basis:
                return last.id
            row = Ranking(experiment_id=experiment_id, created_at=time.time(), source=source, entries=entries,
                          failures=failures, basis=basis)
            s.add(row)
            s.flush()
            return row.id

    @retrying
    def ranking(self, experiment_id: int, source: str = "measured", ranking_id: int | None = None) -> Ranking | None:
        with self.session() as s:
            if ranking_id is not None:
                return s.get(Ranking, ranking_id)
            return s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc())).first()

    @retrying
    def rankings(self, experiment_id: int, source: str = "measured") -> list[Ranking]:
        """Every stored ranking of the experiment from `source`, newest first."""
        with self.session() as s:
            return list(s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id,
                                                        Ranking.source == source).order_by(Ranking.id.desc())))


def _kind(basis: dict | None) -> str:
    """"full" or "budget": a ranking's kind by the strategy its basis names (none named: full)."""
    return "full" if (basis or {}).get("strategy", "full") == "full" else "budget"
