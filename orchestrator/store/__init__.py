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

The package: `schema` (the tables), `engine` (connection, transactions, retries), `versions` (creation and
migration), and the queries grouped by who uses them: `experiments` (the planner), `leases` (the scheduler),
`changes` (the change log), `results` (export, report, ranking), `rankings`, `rekeys` (old results kept
visible). `Store` composes them.
"""
from __future__ import annotations

from orchestrator.store.changes import ChangeQueries
from orchestrator.store.engine import StoreError, StoreUnavailable
from orchestrator.store.experiments import ExperimentQueries
from orchestrator.store.leases import LeaseQueries
from orchestrator.store.rankings import RankingQueries
from orchestrator.store.rekeys import RekeyQueries, program_versions
from orchestrator.store.results import ResultQueries, identity_of
from orchestrator.store.schema import (DONE, FAILED, INTERRUPTED, PENDING, RUNNING, STATES, Attempt, Base,
                                       DatasetStats, Evaluation, Experiment, ExperimentNode, ImageMetric,
                                       ImportedResult, Meta, Node, NodeChange, Prediction, Ranking, Rekey)
from orchestrator.store.versions import SCHEMA_VERSION, SchemaVersions

__all__ = ["Store", "StoreError", "StoreUnavailable", "SCHEMA_VERSION", "STATES", "PENDING", "RUNNING", "DONE",
           "FAILED", "INTERRUPTED", "Attempt", "Base", "DatasetStats", "Evaluation", "Experiment", "ExperimentNode",
           "ImageMetric", "ImportedResult", "Meta", "Node", "NodeChange", "Prediction", "Ranking", "Rekey", "identity_of",
           "program_versions"]


class Store(ExperimentQueries, LeaseQueries, ChangeQueries, ResultQueries, RankingQueries, RekeyQueries,
            SchemaVersions):
    """Typed access to the store. Open with `Store(url)`; every method runs in its own short transaction."""
