"""The schema version: creating a new store, migrating an older one in place, refusing a newer one untouched.

Migrations are Alembic revisions shipped in `orchestrator/store/migrations/versions/` and run from here (no
alembic.ini). Every opening that has something to do (create, upgrade) runs it in ONE transaction, with a lock
taken first: `BEGIN IMMEDIATE` on SQLite (whose Python driver otherwise runs DDL outside a transaction: the
connection is put in autocommit and the transaction is begun by hand), an advisory transaction lock on
PostgreSQL (its DDL is transactional). A failed upgrade therefore leaves the store as it was, and two programs
opening an old store at once upgrade it once.

Stores from before Alembic have no `alembic_version` table; their revision is read from `meta.schema_version`
and the tables present (version 1 without `attempts` → 0001, with it → 0002, version 2 → 0003), stamped, and
upgraded in the same transaction. `meta.schema_version` is kept (3 from revision 0004 on) so that programs from
before Alembic refuse newer stores. A store whose revision this program does not know is newer: refused untouched.
"""
from __future__ import annotations

import functools
import time
from pathlib import Path

from sqlalchemy import create_engine, event, inspect, text
from sqlalchemy.engine import Connection
from sqlalchemy.exc import DBAPIError, OperationalError

from orchestrator.secrets import redact
from orchestrator.store.engine import StoreBase, StoreError, _sqlite_pragmas, _transient, retrying
from orchestrator.store.schema import Base

SCHEMA_VERSION = 3          # meta.schema_version from the first Alembic revision on; revisions decide the rest
MIGRATIONS = Path(__file__).resolve().parent / "migrations"
LEGACY = {2: "0003"}        # meta.schema_version of a store without alembic_version -> its revision
_PG_LOCK = 5347415245       # advisory lock id (pg_advisory_xact_lock) serialising creation and upgrades


@functools.lru_cache(maxsize=1)
def scripts():
    """The migration scripts shipped with the program (alembic ScriptDirectory)."""
    from alembic.script import ScriptDirectory
    return ScriptDirectory(str(MIGRATIONS))


def head() -> str:
    heads = scripts().get_heads()
    if len(heads) != 1:   # two revisions on one parent: tests/test_store_migrations.py fails on this too
        raise StoreError(f"the store's migrations have {len(heads)} heads ({', '.join(heads)}); one expected")
    return heads[0]


def known(revision: str) -> bool:
    from alembic.util import CommandError
    try:
        return scripts().get_revision(revision) is not None
    except CommandError:
        return False


def _legacy_revision(version: int, tables: set[str]) -> str | None:
    """The revision of a store made before Alembic, from its schema_version and its tables."""
    if version == 1:
        return "0002" if "attempts" in tables else "0001"
    return LEGACY.get(version)


class SchemaVersions(StoreBase):
    """Creation, version check and migration (mixed into `Store`)."""

    @retrying   # a server that does not answer is retried like any later call, then StoreUnavailable (exit 1)
    def _check_schema(self, create: bool) -> None:
        for attempt in range(5):  # another orchestrator may be creating the same store right now
            try:
                return self._check_schema_once(create)
            except DBAPIError as exc:  # OperationalError (SQLite), IntegrityError/ProgrammingError (PostgreSQL)
                if _transient(exc, self.engine.dialect.name):
                    raise
                racing = any(w in str(exc) for w in ("already exists", "duplicate key"))
                if not racing or attempt == 4:
                    raise StoreError(f"cannot open store {self.display_url}: {redact(str(exc.orig))}") from None
                time.sleep(0.2)

    def _versions(self, conn: Connection) -> tuple[set[str], int | None, str | None]:
        """(tables, meta.schema_version, alembic revision) as the store has them."""
        tables = set(inspect(conn).get_table_names())
        version = revision = None
        if "meta" in tables:
            row = conn.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).first()
            version = int(row[0]) if row else None
        if "alembic_version" in tables and (version is None or version >= SCHEMA_VERSION):
            # (below 3 the store was last written by a program from before Alembic: meta decides)
            revision = conn.execute(text("SELECT version_num FROM alembic_version")).scalar()
        return tables, version, revision

    def _refusal(self, tables: set[str], version: int | None, revision: str | None) -> str | None:
        """Why this program must not touch the store (None: it may create, upgrade or use it)."""
        if tables and "meta" not in tables:
            return f"{self.display_url} is not a store of this program (no meta table); refusing to touch it"
        if version is not None and version > SCHEMA_VERSION or revision is not None and not known(revision):
            what = f"schema version {version}" + (f" (revision {revision})" if revision else "")
            return (f"store {self.display_url} has {what}, newer than this program's {SCHEMA_VERSION} (revision "
                    f"{head()}): upgrade the program (the store was left untouched)")
        ours = set(Base.metadata.tables)
        if revision is None and tables and (version is None and not tables <= ours or version is not None and (
                version < SCHEMA_VERSION and _legacy_revision(version, tables) is None or version == SCHEMA_VERSION)):
            return (f"store {self.display_url} has schema version {version or 0}, which this program cannot "
                    f"migrate to {SCHEMA_VERSION}; the store was left untouched")
        return None

    def _check_schema_once(self, create: bool) -> None:
        try:
            with self.engine.connect() as conn:
                tables, version, revision = self._versions(conn)
        except OperationalError as exc:
            if _transient(exc, self.engine.dialect.name):
                raise
            raise StoreError(f"cannot open store {self.display_url}: {redact(str(exc.orig))}") from None
        refusal = self._refusal(tables, version, revision)
        if refusal:
            raise StoreError(refusal)
        if not tables and not create:
            raise StoreError(f"store {self.display_url} is empty")
        if revision == head():
            return
        self._upgrade()

    def _migration_engine(self):
        """An engine whose transactions really include DDL: on SQLite the driver's own transaction handling is
        switched off and `BEGIN IMMEDIATE` (the write lock, taken at once) issued by hand."""
        if self.engine.dialect.name != "sqlite":
            return self.engine, False
        engine = create_engine(self.engine.url, connect_args={"timeout": 30, "check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _connect(dbapi_connection, record):
            _sqlite_pragmas(dbapi_connection, record)
            dbapi_connection.isolation_level = None   # no implicit BEGIN/COMMIT by the driver

        @event.listens_for(engine, "begin")
        def _begin(conn):
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        return engine, True

    def _upgrade(self) -> None:
        """Create, or stamp and upgrade, in one locked transaction; the state is read again under the lock."""
        engine, own = self._migration_engine()
        try:
            with engine.begin() as conn:
                if conn.dialect.name == "postgresql":  # concurrent CREATE TABLEs collide in pg_type: one at a time
                    conn.execute(text(f"SELECT pg_advisory_xact_lock({_PG_LOCK})"))
                self._upgrade_in(conn)
        except (StoreError, DBAPIError):
            raise
        except Exception as exc:   # a revision failed: its transaction was rolled back
            raise StoreError(f"upgrading store {self.display_url} to revision {head()} failed "
                             f"({type(exc).__name__}: {redact(str(exc))}); the store was left as it was") from exc
        finally:
            if own:
                engine.dispose()

    def _upgrade_in(self, conn: Connection) -> None:
        from alembic.migration import MigrationContext
        from alembic.operations import Operations
        tables, version, revision = self._versions(conn)
        refusal = self._refusal(tables, version, revision)
        if refusal:
            raise StoreError(refusal)
        if revision == head():
            return    # another program did it while we waited for the lock
        context = MigrationContext.configure(connection=conn, opts={
            "fn": lambda rev, _ctx: scripts()._upgrade_revs(head(), rev)})
        if not tables or version is None and tables <= set(Base.metadata.tables):
            # a new store (or one half-created by a program from before Alembic): the tables as they are now
            Base.metadata.create_all(conn)
            conn.execute(text("DELETE FROM meta WHERE key = 'schema_version'"))
            conn.execute(text("INSERT INTO meta (key, value) VALUES ('schema_version', :v)"),
                         {"v": str(SCHEMA_VERSION)})
            context.stamp(scripts(), head())
            return
        if revision is None:
            if "alembic_version" in tables:   # left by a later program, then written by an earlier one
                conn.execute(text("DELETE FROM alembic_version"))
            context.stamp(scripts(), _legacy_revision(version, tables))
        with Operations.context(context):
            context.run_migrations()
