"""The store's tables (SQLAlchemy 2 typed ORM): the one place the schema is written down.

A change here needs a migration revision in `orchestrator/store/migrations/versions/` (see the README there);
`tests/test_store_migrations.py` checks that the migrations build exactly these tables.
"""
from __future__ import annotations

from sqlalchemy import JSON, Boolean, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

PENDING, RUNNING, DONE, FAILED, INTERRUPTED = "pending", "running", "done", "failed", "interrupted"
STATES = (PENDING, RUNNING, DONE, FAILED, INTERRUPTED)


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
    # how the key was derived (orchestrator.planning.plan.KEY_SCHEME); NULL: by a program from before revision 0005
    key_scheme: Mapped[str | None] = mapped_column(String(32), nullable=True)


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


class StepTiming(Base):
    """A measured training-step and evaluation time (`orchestrate models bench`; read by dry runs through
    `orchestrator.running.timings`): one row per model, arguments, device name, batch, crop and precision."""
    __tablename__ = "step_timings"
    __table_args__ = (UniqueConstraint("model", "model_args", "device_name", "batch", "crop_h", "crop_w", "precision",
                                       name="uq_step_timing"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    model: Mapped[str] = mapped_column(String(300))
    model_args: Mapped[str] = mapped_column(String(2000))      # canonical JSON ("{}": the defaults)
    device: Mapped[str] = mapped_column(String(32))            # cpu | cuda
    device_name: Mapped[str] = mapped_column(String(300))
    batch: Mapped[int] = mapped_column(Integer)
    crop_h: Mapped[int] = mapped_column(Integer)
    crop_w: Mapped[int] = mapped_column(Integer)
    precision: Mapped[str] = mapped_column(String(8))
    steps: Mapped[int] = mapped_column(Integer)
    train_step_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    eval_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    measured_at: Mapped[float] = mapped_column(Float)


class Rekey(Base):
    """A stored node moved to the key the current program derives for it, its inputs proven equal
    (`orchestrator.planning.earlier`): `scheme` names the earlier derivation its old key came from."""
    __tablename__ = "rekeys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    old_key: Mapped[str] = mapped_column(String(64), index=True)
    new_key: Mapped[str] = mapped_column(String(64))
    scheme: Mapped[str] = mapped_column(String(64))
    at: Mapped[float] = mapped_column(Float)


Index("ix_nodes_state_lease", Node.state, Node.lease_expires)
