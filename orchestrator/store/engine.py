"""Opening a store: the engine (SQLite pragmas, PostgreSQL pre-ping), short transactions, transient-error retries,
and the helpers every query module shares (conditional inserts, the change log, finite numbers)."""
from __future__ import annotations

import functools
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from orchestrator.secrets import mask_url, redact
from orchestrator.store.schema import NodeChange
from stereo.errors import StereoError


class StoreError(StereoError):
    """The store cannot be opened, has another schema version, or is not a store of this program."""


class StoreUnavailable(StoreError):
    """The store stayed unreachable (locked, connection refused) for longer than the retry window: the
    orchestrator stops with exit status 1 (not a user error; running Slurm jobs go on and are re-attached)."""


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


def retrying(method):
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


def finite(v):
    """A float, or None for anything that is not a finite number (NaN, inf, text)."""
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if f == f and f not in (float("inf"), float("-inf")) else None


def usable_folder(folder: Path, what: str) -> Path:
    """Create `folder` and prove a file can be written there: a folder that cannot hold files (`/proc/x`,
    `/sys/kernel/x`, a read-only mount; `os.access` says yes to root) is a StoreError naming it (exit 2)."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise StoreError(f"cannot write {what} into {folder}: {exc.strerror or exc} (give --results DIR, or "
                         f"--store URL, somewhere writable)") from None
    return folder


def run_folder(stored: str | None, results, key: str) -> Path:
    """A node's run folder. Stored relative to the results folder (`runs/KEY`), so that a copied or moved
    results folder reads its own runs; an absolute path (stored by older versions) is read where it points
    unless this results folder holds that run itself (a copy then never reads the original's logs)."""
    results = Path(results)
    mine = results / "runs" / key
    if not stored:
        return mine
    path = Path(stored)
    if not path.is_absolute():
        return results / path
    return mine if mine.is_dir() or not path.is_dir() else path


def results_folder_of(url: str) -> Path | None:
    """The results folder of a SQLite store file (its folder), None for a server."""
    return Path(url[len("sqlite:///"):]).parent if url.startswith("sqlite:///") else None


class StoreBase:
    """The connection and what every query module shares. Every public method runs in its own short transaction."""

    def __init__(self, url: str, *, create: bool = True, retry_seconds: float = 60.0, busy_timeout: float = 30.0):
        self.url = url
        self.display_url = mask_url(url)        # what messages show: the password as ***
        self.retry_seconds = retry_seconds      # how long transient errors are retried before StoreUnavailable
        self.transient_errors = 0               # how many were retried (tests, benchmarks)
        if url.startswith("sqlite:///") and not url.startswith("sqlite:///:memory:"):
            path = Path(url[len("sqlite:///"):])
            if not create and not path.exists():
                raise StoreError(f"no store at {path} (nothing has been run with this --results/--store yet)")
            if not path.exists():
                usable_folder(path.parent, "the store")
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
        self._check_schema(create)   # orchestrator.store.versions

    @contextmanager
    def session(self) -> Iterator[Session]:
        with self._session() as s:
            with s.begin():
                yield s

    def close(self) -> None:
        self.engine.dispose()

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

    def _log_change(self, s: Session, rows: list[dict]) -> None:
        """Append state changes (same transaction as the change itself) for `changes_since` readers."""
        if rows:
            now = time.time()
            s.execute(NodeChange.__table__.insert(), [dict(r, at=now) for r in rows])
