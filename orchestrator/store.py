"""The result store: one SQLAlchemy 2 schema for every node, evaluation, ranking and imported result.

Why a database: results must outlive processes, be shared by orchestrators running at the same time, and be
queried by reports without reading logs. SQLite (WAL, busy timeout) by default; any SQLAlchemy URL works.
Node claims are conditional UPDATEs (`... WHERE key = ? AND <claimable>`), atomic on SQLite and PostgreSQL
alike, so two orchestrators never run one node twice. Only the orchestrator process writes here; jobs write
files into their run folder.
"""
from __future__ import annotations

import json
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

from sqlalchemy import (JSON, Boolean, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint, create_engine,
                        delete, event, func, or_, select, text, update)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

from stereo.errors import StereoError

SCHEMA_VERSION = 1

PENDING, RUNNING, DONE, FAILED, INTERRUPTED = "pending", "running", "done", "failed", "interrupted"
STATES = (PENDING, RUNNING, DONE, FAILED, INTERRUPTED)


class StoreError(StereoError):
    """The store cannot be opened, has another schema version, or is not a store of this program."""


class Base(DeclarativeBase):
    pass


class Meta(Base):
    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Experiment(Base):
    __tablename__ = "experiments"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    protocol: Mapped[str] = mapped_column(String(64))
    benchmarks: Mapped[list] = mapped_column(JSON)          # benchmark ids in column order
    config: Mapped[dict] = mapped_column(JSON)              # the configuration as loaded (plain data)
    updated_at: Mapped[float] = mapped_column(Float)


class Node(Base):
    __tablename__ = "nodes"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    kind: Mapped[str] = mapped_column(String(32), index=True)
    name: Mapped[str] = mapped_column(String(300))
    spec: Mapped[dict] = mapped_column(JSON)
    deps: Mapped[list] = mapped_column(JSON)
    state: Mapped[str] = mapped_column(String(16), index=True, default=PENDING)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[float] = mapped_column(Float)
    started_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    finished_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    seconds: Mapped[float | None] = mapped_column(Float, nullable=True)
    host: Mapped[str | None] = mapped_column(String(200), nullable=True)
    code_commit: Mapped[str | None] = mapped_column(String(64), nullable=True)
    code_dirty: Mapped[bool | None] = mapped_column(Boolean, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires: Mapped[float | None] = mapped_column(Float, nullable=True)
    heartbeat_at: Mapped[float | None] = mapped_column(Float, nullable=True)
    job_id: Mapped[str | None] = mapped_column(String(200), nullable=True)
    run_dir: Mapped[str | None] = mapped_column(Text, nullable=True)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)   # the job's result.json


class ExperimentNode(Base):
    """Which nodes an experiment uses, in which role (baseline, single, mix, custom, pretrain, eval)."""
    __tablename__ = "experiment_nodes"
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"), primary_key=True)
    node_key: Mapped[str] = mapped_column(ForeignKey("nodes.key", ondelete="CASCADE"), primary_key=True)
    role: Mapped[str] = mapped_column(String(32))
    label: Mapped[str] = mapped_column(String(300))            # row name: SF, FSD, MIX 3 ...
    datasets: Mapped[list] = mapped_column(JSON)               # training datasets of the model (names)
    k: Mapped[int | None] = mapped_column(Integer, nullable=True)
    ranking_id: Mapped[int | None] = mapped_column(ForeignKey("rankings.id"), nullable=True)


class Evaluation(Base):
    __tablename__ = "evaluations"
    __table_args__ = (UniqueConstraint("node_key", name="uq_evaluation_node"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    node_key: Mapped[str] = mapped_column(ForeignKey("nodes.key", ondelete="CASCADE"))
    model_key: Mapped[str] = mapped_column(String(64), index=True)    # the trained model evaluated
    benchmark: Mapped[str] = mapped_column(String(32))
    dataset: Mapped[str] = mapped_column(String(200))
    protocol: Mapped[str] = mapped_column(String(64))
    metric: Mapped[str] = mapped_column(String(16))                   # the headline metric's name
    value: Mapped[float | None] = mapped_column(Float, nullable=True)  # the headline value
    metrics: Mapped[dict] = mapped_column(JSON)                       # every mean metric
    n_images: Mapped[int] = mapped_column(Integer)


class ImageMetric(Base):
    __tablename__ = "image_metrics"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    evaluation_id: Mapped[int] = mapped_column(ForeignKey("evaluations.id", ondelete="CASCADE"), index=True)
    image: Mapped[str] = mapped_column(String(300))
    valid_pixels: Mapped[int | None] = mapped_column(Integer, nullable=True)
    metrics: Mapped[dict] = mapped_column(JSON)


class Prediction(Base):
    """A saved prediction file (for the qualitative figure)."""
    __tablename__ = "predictions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    evaluation_id: Mapped[int] = mapped_column(ForeignKey("evaluations.id", ondelete="CASCADE"), index=True)
    image: Mapped[str] = mapped_column(String(300))
    path: Mapped[str] = mapped_column(Text)


class Ranking(Base):
    __tablename__ = "rankings"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"), index=True)
    created_at: Mapped[float] = mapped_column(Float)
    source: Mapped[str] = mapped_column(String(32))     # measured | imported
    entries: Mapped[list] = mapped_column(JSON)         # [{"dataset", "label", "rank", "mean", "metrics", "node"}]
    failures: Mapped[list] = mapped_column(JSON)        # [{"dataset", "reason"}]


class DatasetStats(Base):
    __tablename__ = "dataset_stats"
    __table_args__ = (UniqueConstraint("experiment_id", "dataset", name="uq_stats"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    experiment_id: Mapped[int] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    dataset: Mapped[str] = mapped_column(String(200))
    fingerprint: Mapped[str | None] = mapped_column(String(64), nullable=True)
    stats: Mapped[dict] = mapped_column(JSON)


class ImportedResult(Base):
    __tablename__ = "imported_results"
    __table_args__ = (UniqueConstraint("identity", name="uq_imported"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    identity: Mapped[str] = mapped_column(String(64))   # hash of (name, kind, datasets, source)
    name: Mapped[str] = mapped_column(String(300))
    kind: Mapped[str] = mapped_column(String(32))       # baseline | single | mix | method
    datasets: Mapped[list] = mapped_column(JSON)
    metrics: Mapped[dict] = mapped_column(JSON)         # {benchmark: headline value}
    source: Mapped[str] = mapped_column(Text)


Index("ix_nodes_state_lease", Node.state, Node.lease_expires)


def _sqlite_pragmas(dbapi_connection, _record) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def identity_of(name: str, kind: str, datasets: Sequence[str], source: str) -> str:
    import hashlib
    return hashlib.sha256(json.dumps([name, kind, list(datasets), source]).encode()).hexdigest()[:32]


class Store:
    """Typed access to the store. Open with `Store(url)`; every method runs in its own short transaction."""

    def __init__(self, url: str, *, create: bool = True):
        self.url = url
        if url.startswith("sqlite:///") and not url.startswith("sqlite:///:memory:"):
            path = Path(url[len("sqlite:///"):])
            if not create and not path.exists():
                raise StoreError(f"no store at {path} (nothing has been run with this --results/--store yet)")
            path.parent.mkdir(parents=True, exist_ok=True)
        try:
            kwargs: dict[str, Any] = {"future": True}
            if url.startswith("sqlite"):
                kwargs["connect_args"] = {"timeout": 30, "check_same_thread": False}
            self.engine: Engine = create_engine(url, **kwargs)
        except (SQLAlchemyError, ImportError, ValueError) as exc:
            raise StoreError(f"cannot open store {url}: {exc}") from None
        if self.engine.dialect.name == "sqlite":
            event.listen(self.engine, "connect", _sqlite_pragmas)
        self._session = sessionmaker(self.engine, expire_on_commit=False)
        self._check_schema(create)

    # -------------------------------------------------------------------------------------------- schema
    def _check_schema(self, create: bool) -> None:
        for attempt in range(5):  # another orchestrator may be creating the same store right now
            try:
                return self._check_schema_once(create)
            except DBAPIError as exc:  # OperationalError (SQLite), IntegrityError/ProgrammingError (PostgreSQL)
                racing = any(w in str(exc) for w in ("already exists", "duplicate key"))
                if not racing or attempt == 4:
                    raise StoreError(f"cannot open store {self.url}: {exc.orig}") from None
                time.sleep(0.2)

    def _create(self) -> None:
        """Tables and the schema version in one transaction (concurrent creators: the version row is added once)."""
        with self.engine.begin() as conn:
            if conn.dialect.name == "postgresql":  # concurrent CREATE TABLEs collide in pg_type: one creator at a time
                conn.execute(text("SELECT pg_advisory_xact_lock(5347415245)"))
            Base.metadata.create_all(conn)
            with Session(conn) as s:
                self._insert_ignore(s, Meta.__table__, [{"key": "schema_version", "value": str(SCHEMA_VERSION)}])
                s.flush()

    def _check_schema_once(self, create: bool) -> None:
        from sqlalchemy import inspect
        try:
            tables = set(inspect(self.engine).get_table_names())
        except OperationalError as exc:
            raise StoreError(f"cannot open store {self.url}: {exc.orig}") from None
        if not tables:
            if not create:
                raise StoreError(f"store {self.url} is empty")
            self._create()
            return
        if "meta" not in tables:
            raise StoreError(f"{self.url} is not a store of this program (no meta table); refusing to touch it")
        with self.session() as s:
            row = s.get(Meta, "schema_version")
            version = int(row.value) if row else None
        if version is None:
            if "nodes" in tables or not tables - {"meta"}:  # half-created by a concurrent first run: finish it
                self._create()
                return
            version = 0
        if version == SCHEMA_VERSION:
            Base.metadata.create_all(self.engine)  # tables added without a version change (none so far)
            return
        if version > SCHEMA_VERSION:
            raise StoreError(f"store {self.url} has schema version {version}, newer than this program's "
                             f"{SCHEMA_VERSION}: upgrade the program (the store was left untouched)")
        self._migrate(version)

    def _migrate(self, version: int) -> None:
        """Bring an older store up to SCHEMA_VERSION, step by step, each step in one transaction."""
        steps: dict[int, Any] = {}  # version -> callable(session) upgrading to version + 1
        while version < SCHEMA_VERSION:
            step = steps.get(version)
            if step is None:
                raise StoreError(f"store {self.url} has schema version {version}, which this program cannot "
                                 f"migrate to {SCHEMA_VERSION}; the store was left untouched")
            with self.session() as s:
                step(s)
                s.merge(Meta(key="schema_version", value=str(version + 1)))
            version += 1

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._session() as s:
            with s.begin():
                yield s

    def close(self) -> None:
        self.engine.dispose()

    # -------------------------------------------------------------------------------------------- experiments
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

    def experiment(self, name: str | None = None) -> Experiment | None:
        with self.session() as s:
            q = select(Experiment).order_by(Experiment.updated_at.desc())
            if name is not None:
                q = q.where(Experiment.name == name)
            return s.scalars(q).first()

    def experiments(self) -> list[Experiment]:
        with self.session() as s:
            return list(s.scalars(select(Experiment).order_by(Experiment.id)))

    # -------------------------------------------------------------------------------------------- nodes
    def _insert_ignore(self, s: Session, table, rows: list[dict]) -> None:
        """INSERT ... ON CONFLICT DO NOTHING (SQLite and PostgreSQL): concurrent planners add the same keys."""
        if not rows:
            return
        name = self.engine.dialect.name
        if name == "sqlite":
            from sqlalchemy.dialects.sqlite import insert
        elif name == "postgresql":
            from sqlalchemy.dialects.postgresql import insert
        else:
            insert = None
        if insert is not None:
            s.execute(insert(table).on_conflict_do_nothing(), rows)
            return
        from sqlalchemy import insert as plain_insert
        from sqlalchemy.exc import IntegrityError
        for row in rows:  # other databases: one savepoint per row
            try:
                with s.begin_nested():
                    s.execute(plain_insert(table), [row])
            except IntegrityError:
                pass

    def add_nodes(self, nodes: Iterable[dict], experiment_id: int | None = None) -> None:
        """Insert nodes that are new (existing keys keep their state and results) and link them to the experiment.

        Each dict: key, kind, name, spec, deps; optionally role, label, datasets, k, ranking_id (the link).
        Safe when several orchestrators add the same plan at once."""
        nodes = list(nodes)
        now = time.time()
        with self.session() as s:
            self._insert_ignore(s, Node.__table__, [
                {"key": n["key"], "kind": n["kind"], "name": n["name"], "spec": n["spec"], "deps": list(n["deps"]),
                 "state": PENDING, "attempts": 0, "created_at": now} for n in nodes])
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

    def node(self, key: str) -> Node | None:
        with self.session() as s:
            return s.get(Node, key)

    def nodes(self, keys: Iterable[str] | None = None, *, experiment_id: int | None = None) -> list[Node]:
        with self.session() as s:
            q = select(Node)
            if keys is not None:
                q = q.where(Node.key.in_(list(keys)))
            if experiment_id is not None:
                q = q.join(ExperimentNode, ExperimentNode.node_key == Node.key).where(
                    ExperimentNode.experiment_id == experiment_id)
            return list(s.scalars(q.order_by(Node.created_at, Node.key)))

    def states(self, keys: Iterable[str]) -> dict[str, str]:
        keys = list(keys)
        out: dict[str, str] = {}
        with self.session() as s:
            for i in range(0, len(keys), 500):
                out.update(dict(s.execute(select(Node.key, Node.state).where(Node.key.in_(keys[i:i + 500]))).all()))
        return out

    def find_nodes(self, pattern: str) -> list[Node]:
        """Nodes whose key starts with `pattern`, or whose name or kind equals it."""
        with self.session() as s:
            return list(s.scalars(select(Node).where(or_(Node.key.startswith(pattern), Node.name == pattern,
                                                         Node.kind == pattern))))

    def links(self, experiment_id: int) -> list[ExperimentNode]:
        with self.session() as s:
            return list(s.scalars(select(ExperimentNode).where(ExperimentNode.experiment_id == experiment_id)))

    def claim(self, key: str, owner: str, lease_seconds: float, *, host: str | None = None,
              retry_failed: bool = False, code: tuple[str | None, bool | None] = (None, None),
              dead_owner: str | None = None) -> bool:
        """Atomically take a node for `owner`: pending/interrupted (failed with retry_failed), running under an
        expired lease, or running under `dead_owner` (an orchestrator known to be gone). True when this call got it."""
        now = time.time()
        claimable = [Node.state.in_([PENDING, INTERRUPTED] + ([FAILED] if retry_failed else [])),
                     (Node.state == RUNNING) & (Node.lease_expires < now)]
        if dead_owner:
            claimable.append((Node.state == RUNNING) & (Node.lease_owner == dead_owner))
        with self.session() as s:
            res = s.execute(update(Node).where(Node.key == key, or_(*claimable)).values(
                state=RUNNING, lease_owner=owner, lease_expires=now + lease_seconds, heartbeat_at=now,
                attempts=Node.attempts + 1, started_at=now, finished_at=None, host=host, error=None,
                code_commit=code[0], code_dirty=code[1]).execution_options(synchronize_session=False))
            return res.rowcount == 1

    def heartbeat(self, keys: Sequence[str], owner: str, lease_seconds: float) -> set[str]:
        """Extend the leases `owner` holds; returns the keys whose lease was still ours."""
        if not keys:
            return set()
        now = time.time()
        with self.session() as s:
            s.execute(update(Node).where(Node.key.in_(list(keys)), Node.lease_owner == owner, Node.state == RUNNING)
                      .values(lease_expires=now + lease_seconds, heartbeat_at=now)
                      .execution_options(synchronize_session=False))
            return set(s.scalars(select(Node.key).where(Node.key.in_(list(keys)), Node.lease_owner == owner,
                                                        Node.state == RUNNING)))

    def set_job(self, key: str, owner: str, job_id: str, run_dir: str) -> None:
        with self.session() as s:
            s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner)
                      .values(job_id=job_id, run_dir=run_dir).execution_options(synchronize_session=False))

    def finish(self, key: str, owner: str, state: str, *, result: dict | None = None, error: str | None = None,
               evaluation: dict | None = None, seconds: float | None = None) -> bool:
        """Record a node's outcome (only by the lease owner); an evaluation result is stored in the same
        transaction, so a node is never `done` without its numbers."""
        now = time.time()
        with self.session() as s:
            node = s.get(Node, key, with_for_update=True)
            if node is None or node.lease_owner != owner or node.state != RUNNING:
                return False
            node.state, node.finished_at, node.error, node.result = state, now, error, result
            node.seconds = seconds if seconds is not None else (now - node.started_at if node.started_at else None)
            node.lease_expires = None
            if evaluation is not None:
                self._store_evaluation(s, key, evaluation)
            return True

    def _store_evaluation(self, s: Session, key: str, ev: dict) -> None:
        s.execute(delete(Evaluation).where(Evaluation.node_key == key))
        s.flush()
        row = Evaluation(node_key=key, model_key=ev["model_key"], benchmark=ev["benchmark"], dataset=ev["dataset"],
                         protocol=ev["protocol"], metric=ev["metric"], value=_finite(ev.get("value")),
                         metrics={k: _finite(v) for k, v in (ev.get("mean") or {}).items()},
                         n_images=len(ev.get("images") or []))
        s.add(row)
        s.flush()
        s.add_all([ImageMetric(evaluation_id=row.id, image=str(im.get("name")), valid_pixels=im.get("valid_pixels"),
                               metrics={k: _finite(v) for k, v in im.items() if k not in ("name", "valid_pixels")})
                   for im in ev.get("images") or []])
        s.add_all([Prediction(evaluation_id=row.id, image=str(name), path=str(path))
                   for name, path in (ev.get("predictions") or {}).items()])

    def release(self, key: str, owner: str, state: str = INTERRUPTED, error: str | None = None) -> None:
        """Give a claimed node back (Ctrl-C, lost job) so another run can take it."""
        with self.session() as s:
            s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                      .values(state=state, lease_expires=None, finished_at=time.time(), error=error)
                      .execution_options(synchronize_session=False))

    def reset(self, keys: Iterable[str]) -> int:
        """Mark nodes for recomputation (`--rerun`): back to pending, results and evaluations dropped."""
        keys = list(keys)
        if not keys:
            return 0
        with self.session() as s:
            ev_ids = list(s.scalars(select(Evaluation.id).where(Evaluation.node_key.in_(keys))))
            if ev_ids:
                s.execute(delete(ImageMetric).where(ImageMetric.evaluation_id.in_(ev_ids)))
                s.execute(delete(Prediction).where(Prediction.evaluation_id.in_(ev_ids)))
                s.execute(delete(Evaluation).where(Evaluation.id.in_(ev_ids)))
            res = s.execute(update(Node).where(Node.key.in_(keys), Node.state != RUNNING).values(
                state=PENDING, result=None, error=None, attempts=0, finished_at=None, seconds=None)
                .execution_options(synchronize_session=False))
            return res.rowcount

    # -------------------------------------------------------------------------------------------- evaluations
    def evaluations(self, model_keys: Iterable[str] | None = None) -> list[Evaluation]:
        with self.session() as s:
            q = select(Evaluation).join(Node, Node.key == Evaluation.node_key).where(Node.state == DONE)
            if model_keys is not None:
                q = q.where(Evaluation.model_key.in_(list(model_keys)))
            return list(s.scalars(q))

    def image_metrics(self, evaluation_id: int) -> list[ImageMetric]:
        with self.session() as s:
            return list(s.scalars(select(ImageMetric).where(ImageMetric.evaluation_id == evaluation_id)
                                  .order_by(ImageMetric.id)))

    def predictions(self, evaluation_id: int | None = None) -> list[Prediction]:
        with self.session() as s:
            q = select(Prediction)
            if evaluation_id is not None:
                q = q.where(Prediction.evaluation_id == evaluation_id)
            return list(s.scalars(q.order_by(Prediction.id)))

    # -------------------------------------------------------------------------------------------- rankings
    def add_ranking(self, experiment_id: int, entries: list, failures: list, source: str = "measured") -> int:
        with self.session() as s:
            last = s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc())).first()
            if last is not None and last.entries == entries and last.failures == failures:
                return last.id
            row = Ranking(experiment_id=experiment_id, created_at=time.time(), source=source, entries=entries,
                          failures=failures)
            s.add(row)
            s.flush()
            return row.id

    def ranking(self, experiment_id: int, source: str = "measured", ranking_id: int | None = None) -> Ranking | None:
        with self.session() as s:
            if ranking_id is not None:
                return s.get(Ranking, ranking_id)
            return s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc())).first()

    # -------------------------------------------------------------------------------------------- dataset stats
    def set_dataset_stats(self, experiment_id: int, dataset: str, stats: dict, fingerprint: str | None = None) -> None:
        with self.session() as s:
            row = s.scalar(select(DatasetStats).where(DatasetStats.experiment_id == experiment_id,
                                                      DatasetStats.dataset == dataset))
            if row is None:
                s.add(DatasetStats(experiment_id=experiment_id, dataset=dataset, stats=stats, fingerprint=fingerprint))
            else:
                row.stats, row.fingerprint = stats, fingerprint

    def dataset_stats(self, experiment_id: int) -> dict[str, dict]:
        with self.session() as s:
            return {r.dataset: r.stats for r in s.scalars(select(DatasetStats).where(
                DatasetStats.experiment_id == experiment_id))}

    # -------------------------------------------------------------------------------------------- imported results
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
                metrics = {k: _finite(v) for k, v in (r.get("metrics") or {}).items()}
                row = s.scalar(select(ImportedResult).where(ImportedResult.identity == ident))
                if row is None:
                    s.add(ImportedResult(identity=ident, name=r["name"], kind=r["kind"], datasets=datasets,
                                         metrics=metrics, source=source))
                    new += 1
                elif row.metrics != metrics:
                    row.metrics = metrics
        return new

    def imported(self) -> list[ImportedResult]:
        with self.session() as s:
            return list(s.scalars(select(ImportedResult).order_by(ImportedResult.id)))

    def model_links(self, experiment_id: int, roles: Sequence[str]) -> list[tuple]:
        """(node key, role, label, datasets, k, state) of the experiment's model rows, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(ExperimentNode.node_key, ExperimentNode.role, ExperimentNode.label, ExperimentNode.datasets,
                       ExperimentNode.k, Node.state)
                .join(Node, Node.key == ExperimentNode.node_key)
                .where(ExperimentNode.experiment_id == experiment_id, ExperimentNode.role.in_(list(roles)))).all())

    def evaluation_values(self, experiment_id: int) -> list[tuple]:
        """(model key, benchmark, headline value) of every done evaluation of the experiment, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(Evaluation.model_key, Evaluation.benchmark, Evaluation.value)
                .join(Node, Node.key == Evaluation.node_key)
                .join(ExperimentNode, (ExperimentNode.node_key == Evaluation.node_key)
                      & (ExperimentNode.experiment_id == experiment_id))
                .where(Node.state == DONE)).all())

    def counts(self) -> dict[str, int]:
        with self.session() as s:
            return dict(s.execute(select(Node.state, func.count()).group_by(Node.state)).all())


def _finite(v):
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if f == f and f not in (float("inf"), float("-inf")) else None
