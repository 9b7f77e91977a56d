"""The result store: one SQLAlchemy 2 schema for every node, evaluation, ranking and imported result.

Why a database: results must outlive processes, be shared by orchestrators running at the same time, and be
queried by reports without reading logs. SQLite (WAL, busy timeout) by default; any SQLAlchemy URL works.
Claiming and finishing a node are each one conditional UPDATE (`... WHERE key = ? AND state/lease_owner
match`, row count checked), atomic on SQLite and PostgreSQL alike: two orchestrators never both win a node, and a
late finisher's result is kept as a superseded row of `attempts`, never written over the winner's. Every state
change is also appended to `node_changes`, so a waiting scheduler reads only what changed. Transient errors
(SQLite "database is locked", a dropped PostgreSQL connection) are retried with backoff; a store that stays
unreachable raises `StoreUnavailable`. Only the orchestrator process writes here; jobs write files into their run
folder. Passwords in URLs never appear in messages (`orchestrator.secrets`).
"""
from __future__ import annotations

import functools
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

from orchestrator.secrets import mask_url, redact
from stereo.errors import StereoError

SCHEMA_VERSION = 2

PENDING, RUNNING, DONE, FAILED, INTERRUPTED = "pending", "running", "done", "failed", "interrupted"
STATES = (PENDING, RUNNING, DONE, FAILED, INTERRUPTED)


class StoreError(StereoError):
    """The store cannot be opened, has another schema version, or is not a store of this program."""


class StoreUnavailable(StoreError):
    """The store stayed unreachable (locked, connection refused) for longer than the retry window: the
    orchestrator stops with exit status 1 (not a user error; running Slurm jobs go on and are re-attached)."""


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


class Attempt(Base):
    """Every outcome an orchestrator tried to record for a node. `superseded`: the finisher had lost its lease
    (another orchestrator had taken the node over), so this result was kept here and never became the node's."""
    __tablename__ = "attempts"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    node_key: Mapped[str] = mapped_column(String(64), index=True)
    attempt: Mapped[int | None] = mapped_column(Integer, nullable=True)   # the node's attempt counter then
    owner: Mapped[str] = mapped_column(String(200))
    state: Mapped[str] = mapped_column(String(16))
    superseded: Mapped[bool] = mapped_column(Boolean, default=False)
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    recorded_at: Mapped[float] = mapped_column(Float)


class NodeChange(Base):
    """Append-only log of state changes (claim, finish, release, reset): what a waiting scheduler polls."""
    __tablename__ = "node_changes"
    seq: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    node_key: Mapped[str] = mapped_column(String(64))
    state: Mapped[str] = mapped_column(String(16))
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_expires: Mapped[float | None] = mapped_column(Float, nullable=True)
    at: Mapped[float] = mapped_column(Float)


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
    # what the ranking was made from: {"benchmarks": {id: {"metric", "protocol"}}, "finetunes": {dataset: key}}
    basis: Mapped[dict | None] = mapped_column(JSON, nullable=True)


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


def _sqlite_pragmas(dbapi_connection, _record, busy_ms: int = 30000) -> None:
    cur = dbapi_connection.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute(f"PRAGMA busy_timeout={int(busy_ms)}")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def _transient(exc: DBAPIError, dialect: str) -> bool:
    """A failure worth retrying: a lost connection, or SQLite busy/locked (another writer holds the file)."""
    if getattr(exc, "connection_invalidated", False):
        return True
    if not isinstance(exc, OperationalError):
        return False
    if dialect != "sqlite":  # PostgreSQL's OperationalErrors are connection problems (refused, dropped, restarting)
        return True
    text = str(exc.orig).lower()
    return any(w in text for w in ("locked", "busy", "unable to open", "disk i/o"))


def _retrying(method):
    """Run a store method (one transaction) again after a transient error, with exponential backoff, for at most
    `store.retry_seconds`; then raise StoreUnavailable naming the (masked) store."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        deadline = time.monotonic() + self.retry_seconds
        delay = 0.05
        while True:
            try:
                return method(self, *args, **kwargs)
            except DBAPIError as exc:
                if not _transient(exc, self.engine.dialect.name):
                    raise
                if time.monotonic() + delay > deadline:
                    why = (str(exc.orig).strip().splitlines() or [type(exc).__name__])[0]
                    raise StoreUnavailable(
                        f"store {self.display_url} unreachable for {self.retry_seconds:g} s ({redact(why)})"
                        f"; stopping (running Slurm jobs go on; run the command again to re-attach)") from None
                self.transient_errors += 1
                time.sleep(delay)
                delay = min(delay * 2, 2.0)
    return wrapper


def identity_of(name: str, kind: str, datasets: Sequence[str], source: str) -> str:
    import hashlib
    return hashlib.sha256(json.dumps([name, kind, list(datasets), source]).encode()).hexdigest()[:32]


class Store:
    """Typed access to the store. Open with `Store(url)`; every method runs in its own short transaction."""

    def __init__(self, url: str, *, create: bool = True, retry_seconds: float = 60.0, busy_timeout: float = 30.0):
        self.url = url
        self.display_url = mask_url(url)        # what messages show: the password as ***
        self.retry_seconds = retry_seconds      # how long transient errors are retried before StoreUnavailable
        self.transient_errors = 0               # how many were retried (tests, benchmarks)
        if url.startswith("sqlite:///") and not url.startswith("sqlite:///:memory:"):
            path = Path(url[len("sqlite:///"):])
            if not create and not path.exists():
                raise StoreError(f"no store at {path} (nothing has been run with this --results/--store yet)")
            path.parent.mkdir(parents=True, exist_ok=True)
        try:
            kwargs: dict[str, Any] = {"future": True, "hide_parameters": True}
            busy_timeout = min(busy_timeout, retry_seconds)   # SQLite's own wait is part of the retry window
            if url.startswith("sqlite"):
                kwargs["connect_args"] = {"timeout": busy_timeout, "check_same_thread": False}
            else:
                kwargs["pool_pre_ping"] = True   # a connection the server dropped is replaced, not used
            self.engine: Engine = create_engine(url, **kwargs)
        except (SQLAlchemyError, ImportError, ValueError) as exc:
            raise StoreError(f"cannot open store {self.display_url}: {redact(str(exc))}") from None
        if self.engine.dialect.name == "sqlite":
            event.listen(self.engine, "connect", functools.partial(_sqlite_pragmas, busy_ms=busy_timeout * 1000))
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
                    raise StoreError(f"cannot open store {self.display_url}: {redact(str(exc.orig))}") from None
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
            raise StoreError(f"cannot open store {self.display_url}: {redact(str(exc.orig))}") from None
        if not tables:
            if not create:
                raise StoreError(f"store {self.display_url} is empty")
            self._create()
            return
        if "meta" not in tables:
            raise StoreError(f"{self.display_url} is not a store of this program (no meta table); refusing to touch it")
        with self.session() as s:
            row = s.get(Meta, "schema_version")
            version = int(row.value) if row else None
        if version is None:
            if tables <= set(Base.metadata.tables):  # half-created by a concurrent first run: finish it
                self._create()
                return
            version = 0
        if version == SCHEMA_VERSION:
            Base.metadata.create_all(self.engine)  # tables added without a version change (none so far)
            return
        if version > SCHEMA_VERSION:
            raise StoreError(f"store {self.display_url} has schema version {version}, newer than this program's "
                             f"{SCHEMA_VERSION}: upgrade the program (the store was left untouched)")
        self._migrate(version)

    def _migrate(self, version: int) -> None:
        """Bring an older store up to SCHEMA_VERSION, step by step, each step in one transaction."""
        steps: dict[int, Any] = {  # version -> callable(session) upgrading to version + 1
            1: lambda s: s.execute(text("ALTER TABLE rankings ADD COLUMN basis JSON")),
        }
        while version < SCHEMA_VERSION:
            step = steps.get(version)
            if step is None:
                raise StoreError(f"store {self.display_url} has schema version {version}, which this program cannot "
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
    @_retrying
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

    @_retrying
    def experiment(self, name: str | None = None) -> Experiment | None:
        with self.session() as s:
            q = select(Experiment).order_by(Experiment.updated_at.desc())
            if name is not None:
                q = q.where(Experiment.name == name)
            return s.scalars(q).first()

    @_retrying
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

    @_retrying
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

    @_retrying
    def node(self, key: str) -> Node | None:
        with self.session() as s:
            return s.get(Node, key)

    @_retrying
    def nodes(self, keys: Iterable[str] | None = None, *, experiment_id: int | None = None) -> list[Node]:
        with self.session() as s:
            q = select(Node)
            if keys is not None:
                q = q.where(Node.key.in_(list(keys)))
            if experiment_id is not None:
                q = q.join(ExperimentNode, ExperimentNode.node_key == Node.key).where(
                    ExperimentNode.experiment_id == experiment_id)
            return list(s.scalars(q.order_by(Node.created_at, Node.key)))

    @_retrying
    def states(self, keys: Iterable[str]) -> dict[str, str]:
        keys = list(keys)
        out: dict[str, str] = {}
        with self.session() as s:
            for i in range(0, len(keys), 500):
                out.update(dict(s.execute(select(Node.key, Node.state).where(Node.key.in_(keys[i:i + 500]))).all()))
        return out

    @_retrying
    def find_nodes(self, pattern: str) -> list[Node]:
        """Nodes whose key starts with `pattern`, or whose name or kind equals it."""
        with self.session() as s:
            return list(s.scalars(select(Node).where(or_(Node.key.startswith(pattern), Node.name == pattern,
                                                         Node.kind == pattern))))

    @_retrying
    def links(self, experiment_id: int) -> list[ExperimentNode]:
        with self.session() as s:
            return list(s.scalars(select(ExperimentNode).where(ExperimentNode.experiment_id == experiment_id)))

    def _log_change(self, s: Session, rows: list[dict]) -> None:
        """Append state changes (same transaction as the change itself) for `changes_since` readers."""
        if rows:
            now = time.time()
            s.execute(NodeChange.__table__.insert(), [dict(r, at=now) for r in rows])

    @_retrying
    def claim(self, key: str, owner: str, lease_seconds: float, *, host: str | None = None,
              retry_failed: bool = False, code: tuple[str | None, bool | None] = (None, None)) -> bool:
        """Take a node for `owner` in one conditional UPDATE: pending/interrupted (failed with retry_failed), or
        running under an expired lease. True when this call got it (row count 1). Liveness is the lease only:
        an owner is a random token, never a host or process id."""
        now = time.time()
        claimable = [Node.state.in_([PENDING, INTERRUPTED] + ([FAILED] if retry_failed else [])),
                     (Node.state == RUNNING) & (Node.lease_expires < now)]
        with self.session() as s:
            res = s.execute(update(Node).where(Node.key == key, or_(*claimable)).values(
                state=RUNNING, lease_owner=owner, lease_expires=now + lease_seconds, heartbeat_at=now,
                attempts=Node.attempts + 1, started_at=now, finished_at=None, host=host, error=None,
                code_commit=code[0], code_dirty=code[1]).execution_options(synchronize_session=False))
            if res.rowcount != 1:
                return False
            self._log_change(s, [{"node_key": key, "state": RUNNING, "lease_owner": owner,
                                  "lease_expires": now + lease_seconds}])
            return True

    @_retrying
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

    @_retrying
    def set_job(self, key: str, owner: str, job_id: str, run_dir: str) -> None:
        with self.session() as s:
            s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                      .values(job_id=job_id, run_dir=run_dir).execution_options(synchronize_session=False))

    @_retrying
    def finish(self, key: str, owner: str, state: str, *, result: dict | None = None, error: str | None = None,
               evaluation: dict | None = None, seconds: float | None = None) -> bool:
        """Record a node's outcome in one conditional UPDATE (`state = running AND lease_owner = owner`); an
        evaluation result is stored in the same transaction, so a node is never `done` without its numbers.

        False when `owner` no longer holds the node: its result is then kept as a superseded attempt and the
        winner's stays. Calling it again after a commit whose answer was lost (a dropped connection) is True."""
        now = time.time()
        with self.session() as s:
            values = dict(state=state, finished_at=now, error=error, result=result, lease_expires=None)
            values["seconds"] = seconds if seconds is not None else (
                now - Node.started_at)  # SQL expression: no read before the write
            res = s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                            .values(**values).execution_options(synchronize_session=False))
            won = res.rowcount == 1
            row = s.execute(select(Node.attempts, Node.state, Node.lease_owner, Node.finished_at)
                            .where(Node.key == key)).first()
            if not won and row is not None and row.lease_owner == owner and row.state == state:
                return True   # our own earlier commit (this is a retry after a lost reply)
            s.add(Attempt(node_key=key, attempt=row.attempts if row else None, owner=owner, state=state,
                          superseded=not won, result=result, error=error, recorded_at=now))
            if not won:
                return False
            self._log_change(s, [{"node_key": key, "state": state, "lease_owner": owner, "lease_expires": None}])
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

    @_retrying
    def release(self, key: str, owner: str, state: str = INTERRUPTED, error: str | None = None) -> bool:
        """Give a claimed node back (Ctrl-C, a lost job to retry) so another run can take it; the outcome is kept
        as an attempt. False when `owner` no longer held it."""
        now = time.time()
        with self.session() as s:
            res = s.execute(update(Node).where(Node.key == key, Node.lease_owner == owner, Node.state == RUNNING)
                            .values(state=state, lease_expires=None, finished_at=now, error=error)
                            .execution_options(synchronize_session=False))
            if res.rowcount != 1:
                return False
            attempt = s.scalar(select(Node.attempts).where(Node.key == key))
            s.add(Attempt(node_key=key, attempt=attempt, owner=owner, state=state, superseded=False, error=error,
                          recorded_at=now))
            self._log_change(s, [{"node_key": key, "state": state, "lease_owner": owner, "lease_expires": None}])
            return True

    @_retrying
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
            chosen = list(s.scalars(select(Node.key).where(Node.key.in_(keys), Node.state != RUNNING)))
            res = s.execute(update(Node).where(Node.key.in_(chosen), Node.state != RUNNING).values(
                state=PENDING, result=None, error=None, attempts=0, finished_at=None, seconds=None)
                .execution_options(synchronize_session=False))
            s.execute(update(Attempt).where(Attempt.node_key.in_(chosen)).values(superseded=True)
                      .execution_options(synchronize_session=False))   # a rerun replaces every earlier result
            self._log_change(s, [{"node_key": k, "state": PENDING, "lease_owner": None, "lease_expires": None}
                                 for k in chosen])
            return res.rowcount

    # -------------------------------------------------------------------------------------------- what changed
    @_retrying
    def lease_states(self, keys: Iterable[str]) -> dict[str, tuple]:
        """{key: (state, lease_owner, lease_expires)}: the few columns a scheduler watches, without specs."""
        keys = list(keys)
        out: dict[str, tuple] = {}
        with self.session() as s:
            for i in range(0, len(keys), 500):
                out.update({r[0]: tuple(r[1:]) for r in s.execute(
                    select(Node.key, Node.state, Node.lease_owner, Node.lease_expires)
                    .where(Node.key.in_(keys[i:i + 500]))).all()})
        return out

    @_retrying
    def last_change(self) -> int:
        """The newest change number (0 for none): where a reader starts before taking its first full look."""
        with self.session() as s:
            return s.scalar(select(func.max(NodeChange.seq))) or 0

    @_retrying
    def changes_since(self, seq: int, also: Sequence[int] = ()) -> list[tuple]:
        """State changes numbered above `seq` (plus the numbers in `also`: gaps a reader saw, which a slower
        PostgreSQL transaction may still fill), oldest first: (seq, key, state, lease_owner, lease_expires)."""
        with self.session() as s:
            cond = NodeChange.seq > seq
            if also:
                cond = or_(cond, NodeChange.seq.in_(list(also)))
            return [tuple(r) for r in s.execute(
                select(NodeChange.seq, NodeChange.node_key, NodeChange.state, NodeChange.lease_owner,
                       NodeChange.lease_expires).where(cond).order_by(NodeChange.seq)).all()]

    @_retrying
    def attempts(self, key: str | None = None) -> list[Attempt]:
        """Recorded outcomes (winners and superseded late finishers), oldest first."""
        with self.session() as s:
            q = select(Attempt).order_by(Attempt.id)
            if key is not None:
                q = q.where(Attempt.node_key == key)
            return list(s.scalars(q))

    # -------------------------------------------------------------------------------------------- evaluations
    @_retrying
    def evaluations(self, model_keys: Iterable[str] | None = None) -> list[Evaluation]:
        with self.session() as s:
            q = select(Evaluation).join(Node, Node.key == Evaluation.node_key).where(Node.state == DONE)
            if model_keys is not None:
                q = q.where(Evaluation.model_key.in_(list(model_keys)))
            return list(s.scalars(q))

    @_retrying
    def image_metrics(self, evaluation_id: int) -> list[ImageMetric]:
        with self.session() as s:
            return list(s.scalars(select(ImageMetric).where(ImageMetric.evaluation_id == evaluation_id)
                                  .order_by(ImageMetric.id)))

    @_retrying
    def predictions(self, evaluation_id: int | None = None) -> list[Prediction]:
        with self.session() as s:
            q = select(Prediction)
            if evaluation_id is not None:
                q = q.where(Prediction.evaluation_id == evaluation_id)
            return list(s.scalars(q.order_by(Prediction.id)))

    # -------------------------------------------------------------------------------------------- rankings
    @_retrying
    def add_ranking(self, experiment_id: int, entries: list, failures: list, source: str = "measured",
                    basis: dict | None = None) -> int:
        """Store a ranking snapshot (an unchanged repeat of the latest one returns its id); `basis` records per
        benchmark the metric and protocol it ranked by, and the fine-tune nodes it ranked."""
        with self.session() as s:
            last = s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc())).first()
            if last is not None and last.entries == entries and last.failures == failures and last.basis == basis:
                return last.id
            row = Ranking(experiment_id=experiment_id, created_at=time.time(), source=source, entries=entries,
                          failures=failures, basis=basis)
            s.add(row)
            s.flush()
            return row.id

    @_retrying
    def ranking(self, experiment_id: int, source: str = "measured", ranking_id: int | None = None) -> Ranking | None:
        with self.session() as s:
            if ranking_id is not None:
                return s.get(Ranking, ranking_id)
            return s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id, Ranking.source == source)
                             .order_by(Ranking.id.desc())).first()

    @_retrying
    def rankings(self, experiment_id: int, source: str = "measured") -> list[Ranking]:
        """Every stored ranking of the experiment from `source`, newest first."""
        with self.session() as s:
            return list(s.scalars(select(Ranking).where(Ranking.experiment_id == experiment_id,
                                                        Ranking.source == source).order_by(Ranking.id.desc())))

    # -------------------------------------------------------------------------------------------- dataset stats
    @_retrying
    def set_dataset_stats(self, experiment_id: int, dataset: str, stats: dict, fingerprint: str | None = None) -> None:
        with self.session() as s:
            row = s.scalar(select(DatasetStats).where(DatasetStats.experiment_id == experiment_id,
                                                      DatasetStats.dataset == dataset))
            if row is None:
                s.add(DatasetStats(experiment_id=experiment_id, dataset=dataset, stats=stats, fingerprint=fingerprint))
            else:
                row.stats, row.fingerprint = stats, fingerprint

    @_retrying
    def dataset_stats(self, experiment_id: int) -> dict[str, dict]:
        with self.session() as s:
            return {r.dataset: r.stats for r in s.scalars(select(DatasetStats).where(
                DatasetStats.experiment_id == experiment_id))}

    # -------------------------------------------------------------------------------------------- imported results
    @_retrying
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

    @_retrying
    def imported(self) -> list[ImportedResult]:
        with self.session() as s:
            return list(s.scalars(select(ImportedResult).order_by(ImportedResult.id)))

    @_retrying
    def model_links(self, experiment_id: int, roles: Sequence[str]) -> list[tuple]:
        """(node key, role, label, datasets, k, state) of the experiment's model rows, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(ExperimentNode.node_key, ExperimentNode.role, ExperimentNode.label, ExperimentNode.datasets,
                       ExperimentNode.k, Node.state)
                .join(Node, Node.key == ExperimentNode.node_key)
                .where(ExperimentNode.experiment_id == experiment_id, ExperimentNode.role.in_(list(roles)))).all())

    @_retrying
    def evaluation_values(self, experiment_id: int) -> list[tuple]:
        """(model key, benchmark, headline value) of every done evaluation of the experiment, in one query."""
        with self.session() as s:
            return list(s.execute(
                select(Evaluation.model_key, Evaluation.benchmark, Evaluation.value)
                .join(Node, Node.key == Evaluation.node_key)
                .join(ExperimentNode, (ExperimentNode.node_key == Evaluation.node_key)
                      & (ExperimentNode.experiment_id == experiment_id))
                .where(Node.state == DONE)).all())

    @_retrying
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
