"""Queries of the planner: experiments, the nodes a plan adds, and which rows of an experiment they stand for."""
from __future__ import annotations

import time
from typing import Iterable, Sequence

from sqlalchemy import delete, select, update

from orchestrator.store.engine import StoreBase, retrying
from orchestrator.store.schema import Experiment, ExperimentNode, Node, PENDING


class ExperimentQueries(StoreBase):
    @retrying
    def upsert_experiment(self, name: str, protocol: str, benchmarks: Sequence[str], config: dict) -> int:
        with self.session() as s:
            self._insert_ignore(s, Experiment.__table__, [{"name": name, "protocol": protocol,
                                                           "benchmarks": list(benchmarks), "config": config,
                                                           "updated_at": time.time()}])
        with self.session() as s:
            exp = s.scalar(select(Experiment).where(Experiment.name == name))
            if exp is None:
                exp = Experiment(name=name, protocol=protocol, benchmarks=list(benchmarks), config=config,
                                 updated_at=time.time())
                s.add(exp)
                s.flush()
            else:
                exp.protocol, exp.benchmarks, exp.config, exp.updated_at = protocol, list(benchmarks), config, time.time()
            return exp.id

    @retrying
    def experiment(self, name: str | None = None) -> Experiment | None:
        with self.session() as s:
            q = select(Experiment).order_by(Experiment.updated_at.desc())
            if name is not None:
                q = q.where(Experiment.name == name)
            return s.scalars(q).first()

    @retrying
    def experiments(self) -> list[Experiment]:
        with self.session() as s:
            return list(s.scalars(select(Experiment).order_by(Experiment.id)))

    @retrying
    def add_nodes(self, nodes: Iterable[dict], experiment_id: int | None = None) -> None:
        """Insert nodes that are new (existing keys keep their state and results) and link them to the experiment.

        Each dict: key, kind, name, spec, deps; optionally key_scheme, and role, label, datasets, k, ranking_id
        (the link).
        Safe when several orchestrators add the same plan at once."""
        nodes = list(nodes)
        now = time.time()
        with self.session() as s:
            self._insert_ignore(s, Node.__table__, [
                {"key": n["key"], "kind": n["kind"], "name": n["name"], "spec": n["spec"], "deps": list(n["deps"]),
                 "state": PENDING, "attempts": 0, "created_at": now, "key_scheme": n.get("key_scheme")}
                for n in nodes])
            if experiment_id is None:
                return
            links = [{"experiment_id": experiment_id, "node_key": n["key"], "role": n.get("role", n["kind"]),
                      "label": n.get("label", n["name"]), "datasets": list(n.get("datasets", [])), "k": n.get("k"),
                      "ranking_id": n.get("ranking_id")} for n in nodes]
            current = {row.node_key: row for row in s.scalars(
                select(ExperimentNode).where(ExperimentNode.experiment_id == experiment_id))}
            self._insert_ignore(s, ExperimentNode.__table__, [l for l in links if l["node_key"] not in current])
            fields = ("role", "label", "datasets", "k", "ranking_id")
            for link in links:
                row = current.get(link["node_key"])
                if row is not None and any(getattr(row, f) != link[f] for f in fields):
                    s.execute(update(ExperimentNode).where(
                        ExperimentNode.experiment_id == experiment_id, ExperimentNode.node_key == link["node_key"])
                        .values(**{f: link[f] for f in fields}).execution_options(synchronize_session=False))
            # a row (e.g. MIX 3) now means the node planned for it, not an older one
            wanted = {(l["role"], l["label"]): l["node_key"] for l in links}
            stale = [row.node_key for row in current.values()
                     if wanted.get((row.role, row.label), row.node_key) != row.node_key]
            if stale:
                s.execute(delete(ExperimentNode).where(ExperimentNode.experiment_id == experiment_id,
                                                       ExperimentNode.node_key.in_(stale)))

    @retrying
    def links(self, experiment_id: int) -> list[ExperimentNode]:
        with self.session() as s:
            return list(s.scalars(select(ExperimentNode).where(ExperimentNode.experiment_id == experiment_id)))

    @retrying
    def model_links(self, experiment_id: int, roles: Sequence[str]) -> list[tuple]:
        """(node key, role, label, datasets, k, state) of the experiment's model rows, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(ExperimentNode.node_key, ExperimentNode.role, ExperimentNode.label, ExperimentNode.datasets,
                       ExperimentNode.k, Node.state)
                .join(Node, Node.key == ExperimentNode.node_key)
                .where(ExperimentNode.experiment_id == experiment_id, ExperimentNode.role.in_(list(roles)))).all())
