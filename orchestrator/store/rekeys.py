"""Queries that keep old results visible: moving a stored node to the key the current program derives for it
(`orchestrator.planning.earlier` proves its inputs equal first), and finding the results that belong to an
earlier plan (`status`, `export`, `report` say how many; `export --all` exports them)."""
from __future__ import annotations

import time
from typing import Iterable

from sqlalchemy import delete, func, or_, select, update

from orchestrator.store.engine import StoreBase, retrying
from orchestrator.store.schema import (DONE, RUNNING, Attempt, Evaluation, ExperimentNode, ImageMetric, Node, Prediction,
                                       Ranking, Rekey)


def _renamed(value, mapping: dict[str, str]):
    """`value` (plain JSON data) with every string that is an old key replaced by its new key."""
    if isinstance(value, str):
        return mapping.get(value, value)
    if isinstance(value, list):
        return [_renamed(v, mapping) for v in value]
    if isinstance(value, dict):
        return {k: _renamed(v, mapping) for k, v in value.items()}
    return value


class RekeyQueries(StoreBase):

    @retrying
    def earlier_candidates(self) -> int:
        """How many done nodes have keys derived by a program from before key schemes were recorded."""
        with self.session() as s:
            return s.scalar(select(func.count()).select_from(Node).where(Node.state == DONE,
                                                                         Node.key_scheme.is_(None))) or 0

    @retrying
    def earlier_segments(self) -> list[Node]:
        """The done segment nodes (paused trainings) whose keys were derived before key schemes were recorded."""
        with self.session() as s:
            return list(s.scalars(select(Node).where(Node.kind == "segment", Node.state == DONE,
                                                     Node.key_scheme.is_(None)).order_by(Node.key)))

    @retrying
    def rekey(self, mapping: dict[str, str], scheme: str, key_scheme: str,
              references: dict[str, str] | None = None) -> dict[str, str]:
        """Move each done node `old` of `mapping` (old key -> new key) to its new key, in one transaction: the node
        row with its result, its evaluation (rows keep their ids: per-image metrics and predictions follow), its
        attempts, its experiment links, the keys nodes name in their deps or spec (a segment's `segment_of` and
        `resume`, an evaluation's `model_node`, a model's `resume`), evaluations' model keys, the rankings' node keys.
        A new key already stored is replaced only while it holds no result (pending, failed, interrupted: never
        run to the end). `references`: more {old key: new key} proven equal whose nodes do not move (a stopped
        training never done under its old key): the keys named in deps, specs and rankings follow them too.
        Returns the pairs moved; each is recorded in `rekeys`."""
        if not mapping:
            return {}
        with self.session() as s:
            old_rows = {n.key: n for n in s.scalars(select(Node).where(Node.key.in_(list(mapping)),
                                                                       Node.state == DONE))}
            existing = {n.key: n for n in s.scalars(select(Node).where(Node.key.in_(list(mapping.values()))))}
            moved = {old: new for old, new in mapping.items() if old in old_rows and old != new
                     and (new not in existing or existing[new].state not in (DONE, RUNNING))}
            if not moved:
                return {}
            blocking = [new for new in moved.values() if new in existing]
            if blocking:   # planned but never finished under the new key: the proven-equal result takes its place
                ev_ids = list(s.scalars(select(Evaluation.id).where(Evaluation.node_key.in_(blocking))))
                if ev_ids:
                    s.execute(delete(ImageMetric).where(ImageMetric.evaluation_id.in_(ev_ids)))
                    s.execute(delete(Prediction).where(Prediction.evaluation_id.in_(ev_ids)))
                    s.execute(delete(Evaluation).where(Evaluation.id.in_(ev_ids)))
                s.execute(delete(ExperimentNode).where(ExperimentNode.node_key.in_(blocking)))
                s.execute(delete(Node).where(Node.key.in_(blocking)))
                s.flush()
            names = {**{o: n for o, n in (references or {}).items() if o != n}, **moved}
            columns = [c.key for c in Node.__table__.columns]
            for old, new in moved.items():
                row = {c: getattr(old_rows[old], c) for c in columns}
                s.expunge(old_rows[old])
                row.update(key=new, deps=_renamed(row["deps"], names), spec=_renamed(row["spec"], names),
                           key_scheme=key_scheme)
                s.execute(Node.__table__.insert(), [row])
            old_keys = list(moved)
            for old, new in moved.items():
                s.execute(update(Evaluation).where(Evaluation.node_key == old).values(node_key=new)
                          .execution_options(synchronize_session=False))
                s.execute(update(Evaluation).where(Evaluation.model_key == old).values(model_key=new)
                          .execution_options(synchronize_session=False))
                s.execute(update(Attempt).where(Attempt.node_key == old).values(node_key=new)
                          .execution_options(synchronize_session=False))
            links = list(s.scalars(select(ExperimentNode).where(ExperimentNode.node_key.in_(old_keys))))
            taken = {(l.experiment_id, l.node_key) for l in s.scalars(select(ExperimentNode).where(
                ExperimentNode.node_key.in_(list(moved.values()))))}
            for link in links:
                data = {c.key: getattr(link, c.key) for c in ExperimentNode.__table__.columns}
                s.expunge(link)
                if (data["experiment_id"], moved[data["node_key"]]) not in taken:
                    s.execute(ExperimentNode.__table__.insert(), [dict(data, node_key=moved[data["node_key"]])])
            s.execute(delete(ExperimentNode).where(ExperimentNode.node_key.in_(old_keys)))
            # other nodes naming a moved node among their deps or in their spec
            for key, deps, spec in s.execute(select(Node.key, Node.deps, Node.spec)).all():
                new_deps, new_spec = _renamed(deps, names), _renamed(spec, names)
                if (new_deps, new_spec) != (deps, spec):
                    s.execute(update(Node).where(Node.key == key).values(deps=new_deps, spec=new_spec)
                              .execution_options(synchronize_session=False))
            for ranking in s.scalars(select(Ranking)):
                entries, failures, basis = (_renamed(ranking.entries, names), _renamed(ranking.failures, names),
                                            _renamed(ranking.basis, names))
                if (entries, failures, basis) != (ranking.entries, ranking.failures, ranking.basis):
                    ranking.entries, ranking.failures, ranking.basis = entries, failures, basis
            s.flush()
            s.execute(delete(Node).where(Node.key.in_(old_keys)))
            now = time.time()
            s.add_all([Rekey(old_key=old, new_key=new, scheme=scheme, at=now) for old, new in moved.items()])
            return moved

    @retrying
    def rekeyed(self) -> list[Rekey]:
        with self.session() as s:
            return list(s.scalars(select(Rekey).order_by(Rekey.id)))

    @retrying
    def earlier_results(self, experiment_id: int, current: Iterable[str]) -> list[tuple]:
        """The done evaluations of an earlier plan: not among the `current` keys, and linked to the experiment or
        to none (a re-planned row's old nodes lose their link). (evaluation node key, model key, node name,
        code commit, key scheme), oldest first."""
        current = set(current)
        with self.session() as s:
            linked = select(ExperimentNode.node_key).where(ExperimentNode.experiment_id == experiment_id)
            any_link = select(ExperimentNode.node_key)
            rows = s.execute(
                select(Evaluation.node_key, Evaluation.model_key, Node.name, Node.code_commit, Node.key_scheme)
                .join(Node, Node.key == Evaluation.node_key)
                .where(Node.state == DONE, or_(Node.key.in_(linked), Node.key.not_in(any_link)))
                .order_by(Node.created_at, Node.key)).all()
        return [tuple(r) for r in rows if r[0] not in current]


def program_versions(rows: list[tuple]) -> list[str]:
    """The short code commits (or 'unknown') of `earlier_results` rows, most frequent first."""
    counts: dict[str, int] = {}
    for row in rows:
        version = (row[3] or "unknown")[:7]
        counts[version] = counts.get(version, 0) + 1
    return sorted(counts, key=lambda v: (-counts[v], v))

