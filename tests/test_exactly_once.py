"""Exactly-once recording through the store API with real processes: a late finisher racing a takeover never
overwrites the winner (its result is kept as a superseded attempt), on SQLite and on PostgreSQL; lease owners
are random tokens; transient store errors are retried and a store that stays locked raises StoreUnavailable;
the scheduler's view follows the change log (gaps included)."""
from __future__ import annotations

import multiprocessing as mp
import sqlite3
import time

import pytest

from orchestrator.running.scheduler import StateView, new_owner
from orchestrator.store import DONE, RUNNING, NodeChange, Store, StoreUnavailable
from test_postgres_store import pg_url  # noqa: F401  (fixture: a fresh PostgreSQL schema per test)


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experiments.db'}"
    return request.getfixturevalue("pg_url")


def _node(key: str) -> dict:
    return {"key": key, "kind": "finetune", "name": f"finetune:{key}", "spec": {"kind": "finetune"}, "deps": []}


def _late_finisher(url, keys, go, out):
    """The stale owner: it thinks it still holds every node and records its result for each."""
    store = Store(url)
    go.wait()
    out.put(("stale", {k: store.finish(k, "stale", DONE, result={"by": "stale"}) for k in keys}))


def _taker(url, keys, go, out):
    """The new owner: takes each expired node over and records its own result when it got it."""
    store = Store(url)
    go.wait()
    won = {}
    for k in keys:
        won[k] = store.claim(k, "taker", 60) and store.finish(k, "taker", DONE, result={"by": "taker"})
    out.put(("taker", won))


def test_a_late_finisher_never_overwrites_the_winner_two_processes(url):
    keys = [f"n{i:03d}" for i in range(80)]
    store = Store(url)
    store.add_nodes([_node(k) for k in keys])
    assert all(store.claim(k, "stale", 0.2) for k in keys)
    time.sleep(0.4)                                         # every lease has run out: takeover is allowed
    ctx = mp.get_context("fork")
    go, out = ctx.Event(), ctx.Queue()
    procs = [ctx.Process(target=f, args=(url, keys, go, out)) for f in (_late_finisher, _taker)]
    for p in procs:
        p.start()
    go.set()
    results = dict(out.get(timeout=120) for _ in procs)
    for p in procs:
        p.join(30)
    for key in keys:
        node = store.node(key)
        stale_won, taker_won = results["stale"][key], results["taker"][key]
        assert stale_won != taker_won                       # exactly one of them recorded the node
        winner = "stale" if stale_won else "taker"
        assert node.state == DONE and node.result == {"by": winner} and node.lease_owner == winner
        rows = store.attempts(key)
        assert [(a.owner, a.superseded) for a in rows if not a.superseded] == [(winner, False)]
        if taker_won:                                       # the stale result is kept, marked, never the node's
            assert [(a.owner, a.result) for a in rows if a.superseded] == [("stale", {"by": "stale"})]
    assert 0 < sum(results["taker"].values()) or 0 < sum(results["stale"].values())


def test_finish_repeated_after_a_lost_reply_is_recorded_once(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 's.db'}")
    store.add_nodes([_node("a")])
    assert store.claim("a", "me", 60)
    assert store.finish("a", "me", DONE, result={"x": 1})
    assert store.finish("a", "me", DONE, result={"x": 1})   # the retry of a commit whose answer was lost
    assert [(a.owner, a.superseded) for a in store.attempts("a")] == [("me", False)]
    assert not store.finish("a", "other", DONE, result={"x": 2})
    assert store.node("a").result == {"x": 1}


def test_lease_owners_are_random_tokens():
    owners = {new_owner() for _ in range(100)}
    assert len(owners) == 100 and all(len(o) == 32 and int(o, 16) >= 0 for o in owners)


def _hold_lock(path, seconds, ready):
    con = sqlite3.connect(path)
    con.execute("BEGIN EXCLUSIVE")
    ready.set()
    time.sleep(seconds)
    con.rollback()
    con.close()


def test_a_locked_sqlite_store_is_retried_then_reported_unavailable(tmp_path):
    path = tmp_path / "s.db"
    Store(f"sqlite:///{path}").add_nodes([_node("a"), _node("b")])
    store = Store(f"sqlite:///{path}", busy_timeout=0.05, retry_seconds=20)
    ctx = mp.get_context("fork")
    ready = ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(path), 1.0, ready))
    holder.start()
    ready.wait(30)
    t = time.monotonic()
    assert store.claim("a", "me", 60)                       # waited out the lock with retries
    assert time.monotonic() - t > 0.5 and store.transient_errors > 0
    holder.join(30)
    store = Store(f"sqlite:///{path}", busy_timeout=0.05, retry_seconds=0.5)
    ready = ctx.Event()
    holder = ctx.Process(target=_hold_lock, args=(str(path), 3.0, ready))
    holder.start()
    ready.wait(30)
    with pytest.raises(StoreUnavailable, match=r"unreachable for 0\.5 s \(database is locked\)"):
        store.claim("b", "me", 60)
    holder.join(30)
    assert store.node("b").state == "pending"               # nothing half-written


def test_the_state_view_follows_the_change_log_and_fills_gaps(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 's.db'}")
    store.add_nodes([_node(k) for k in "abc"])
    view = StateView(store, list("abc"))
    assert view.rows == {k: ["pending", None, None] for k in "abc"}
    other = Store(store.url)
    assert other.claim("a", "other", 60)
    other.finish("a", "other", DONE, result={})
    assert other.claim("b", "other", 60)
    view.refresh()
    assert view.state("a") == DONE and view.state("b") == RUNNING and view.rows["b"][1] == "other"
    seq = view.seq
    with store.session() as s:   # a change numbered later commits first (a slow PostgreSQL transaction)
        s.add(NodeChange(seq=seq + 2, node_key="b", state=DONE, lease_owner="other", lease_expires=None, at=0))
    view.refresh()
    assert view.state("b") == DONE and seq + 1 in view.gaps
    with store.session() as s:   # ... then the earlier one arrives: read as a filled gap, older than b's DONE
        s.add(NodeChange(seq=seq + 1, node_key="b", state=RUNNING, lease_owner="x", lease_expires=1.0, at=0))
    view.refresh()
    assert view.state("b") == DONE and not view.gaps and view.seq == seq + 2


def test_heartbeat_must_be_below_the_lease(tmp_path, capsys):
    from orchestrator.cli import main
    from orchestrator_data import tiny_experiment
    cfg = tiny_experiment(tmp_path, extra={"executor.lease_seconds": 3, "executor.heartbeat_seconds": 3})
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "key executor.heartbeat_seconds" in err and "must be below executor.lease_seconds (3)" in err
    assert not (tmp_path / "results" / "experiments.db").exists()   # nothing stored
    cfg = tiny_experiment(tmp_path, extra={"executor.max_attempts": 0})
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 2
    assert "key executor.max_attempts" in capsys.readouterr().err


def test_a_dropped_postgresql_connection_is_replaced(pg_url):  # noqa: F811
    from sqlalchemy import create_engine, text
    store = Store(pg_url)
    store.add_nodes([_node("a")])
    with store.engine.connect() as con:   # the pooled connection the next call reuses
        pid = con.execute(text("select pg_backend_pid()")).scalar()
    admin = create_engine(pg_url)
    with admin.begin() as con:            # the server drops it (a restart, an idle timeout, a failover)
        assert con.execute(text("select pg_terminate_backend(:p)"), {"p": pid}).scalar()
    admin.dispose()
    assert store.claim("a", "me", 60) and store.node("a").lease_owner == "me"
