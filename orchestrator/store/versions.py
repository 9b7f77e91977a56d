"""The schema version: creating a new store, migrating an older one in place, refusing a newer one untouched."""
from __future__ import annotations

import time
from typing import Any

from sqlalchemy import text
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session

from orchestrator.secrets import redact
from orchestrator.store.engine import StoreBase, StoreError
from orchestrator.store.schema import Base, Meta

SCHEMA_VERSION = 2


class SchemaVersions(StoreBase):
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
