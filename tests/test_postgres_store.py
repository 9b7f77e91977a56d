"""The store on PostgreSQL (and, for comparison, the same tests on SQLite): schema and version check, node
claims and leases, results with their evaluations; claims from two processes with different owners ("hosts")
never overlap; two orchestrators on one PostgreSQL store run each node exactly once. Every PostgreSQL test gets
a schema of its own (search_path), dropped afterwards."""
from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

from orchestrator_data import tiny_experiment

from orchestrator.store import DONE, FAILED, INTERRUPTED, PENDING, RUNNING, SCHEMA_VERSION, Store, StoreError
from orchestrator.store.engine import run_folder

SMALL_MODEL = {"max_disp": 16, "stem": 8, "feat": 16, "width": 8}

try:  # the SQLite store tests that open their store through `_store(tmp_path)` run here against PostgreSQL too
    import test_store as sqlite_store_tests
    REUSED = sorted(name for name, fn in vars(sqlite_store_tests).items() if name.startswith("test_")
                    and "_store(tmp_path)" in inspect.getsource(fn) and "sqlite" not in inspect.getsource(fn))
except ImportError:
    sqlite_store_tests, REUSED = None, []


@pytest.fixture
def pg_url(postgres_url):
    """A URL whose connections use a fresh, empty schema (dropped at the end of the test)."""
    schema = f"t_{uuid.uuid4().hex[:12]}"
    admin = create_engine(postgres_url)
    with admin.begin() as c:
        c.execute(text(f'CREATE SCHEMA "{schema}"'))
    sep = "&" if "?" in postgres_url else "?"
    yield f"{postgres_url}{sep}options=-csearch_path%3D{schema}"
    with admin.begin() as c:
        c.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
    admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experiments.db'}"
    return request.getfixturevalue("pg_url")


@pytest.mark.parametrize("name", REUSED)
def test_the_sqlite_store_tests_pass_on_postgresql(name, tmp_path, pg_url, monkeypatch):
    monkeypatch.setattr(sqlite_store_tests, "_store", lambda _tmp: Store(pg_url))
    getattr(sqlite_store_tests, name)(tmp_path)


def rows(n: int, prefix: str = "k") -> list[dict]:
    return [{"key": f"{prefix}{i:03d}", "kind": "evaluate", "name": f"eval:{i}", "spec": {"i": i, "nested": [i, {"a": i}]},
             "deps": [], "role": "eval", "label": f"E{i}"} for i in range(n)]


def test_schema_is_created_versioned_and_reopened(url):
    store = Store(url)
    exp = store.upsert_experiment("paper", "stereo-anything", ["kitti15", "eth3d"], {"seed": 0})
    store.add_nodes(rows(3), exp)
    store.close()
    again = Store(url, create=False)
    assert [n.key for n in again.nodes(experiment_id=exp)] == ["k000", "k001", "k002"]
    assert again.node("k001").spec == {"i": 1, "nested": [1, {"a": 1}]}
    assert again.experiment("paper").benchmarks == ["kitti15", "eth3d"]
    engine = create_engine(url)
    with engine.connect() as c:
        assert c.execute(text("SELECT value FROM meta WHERE key = 'schema_version'")).scalar() == str(SCHEMA_VERSION)
    again.close()


def test_a_newer_schema_is_refused_and_left_untouched(url):
    Store(url).close()
    engine = create_engine(url)
    with engine.begin() as c:
        c.execute(text("UPDATE meta SET value = :v WHERE key = 'schema_version'"), {"v": str(SCHEMA_VERSION + 1)})
    with pytest.raises(StoreError, match="newer than this program"):
        Store(url)
    with engine.connect() as c:
        assert c.execute(text("SELECT value FROM meta")).scalar() == str(SCHEMA_VERSION + 1)
    engine.dispose()


def test_a_foreign_database_is_not_touched(url):
    engine = create_engine(url)
    with engine.begin() as c:
        c.execute(text("CREATE TABLE customers (id INTEGER PRIMARY KEY)"))
    with pytest.raises(StoreError, match="not a store of this program"):
        Store(url)
    engine.dispose()


def test_claims_are_exclusive_and_leases_expire(url):
    store = Store(url)
    store.add_nodes(rows(2))
    assert store.claim("k000", "hostA:1:a", 0.5, host="hostA")
    assert not store.claim("k000", "hostB:2:b", 0.5, host="hostB")
    assert store.heartbeat(["k000"], "hostA:1:a", 0.5) == {"k000"}
    assert store.heartbeat(["k000"], "hostB:2:b", 0.5) == set()
    time.sleep(0.7)   # A stops renewing: its lease runs out and B takes the node over
    assert store.claim("k000", "hostB:2:b", 30, host="hostB")
    assert store.heartbeat(["k000"], "hostA:1:a", 30) == set()          # A learns it lost the node
    assert not store.finish("k000", "hostA:1:a", DONE, result={"status": "ok"})
    assert store.finish("k000", "hostB:2:b", DONE, result={"status": "ok", "outputs": {"x": 1}}, seconds=2.0)
    node = store.node("k000")
    assert (node.state, node.attempts, node.host, node.result["outputs"], node.seconds) == \
        (DONE, 2, "hostB", {"x": 1}, 2.0)
    assert not store.claim("k000", "hostC:3:c", 30)                     # done nodes are never claimed again
    assert store.claim("k001", "hostC:3:c", 30)
    assert not store.claim("k001", "hostA:1:a", 30)                     # a live lease, whoever asks
    store.release("k001", "hostC:3:c", INTERRUPTED, error="interrupted")
    assert store.node("k001").state == INTERRUPTED
    assert store.claim("k001", "hostA:1:a", 30)
    store.finish("k001", "hostA:1:a", FAILED, error="boom")
    assert not store.claim("k001", "hostB:2:b", 30)
    assert store.claim("k001", "hostB:2:b", 30, retry_failed=True)
    assert store.counts() == {DONE: 1, RUNNING: 1}


def test_an_evaluation_is_stored_with_its_node_and_reset_drops_it(url):
    store = Store(url)
    exp = store.upsert_experiment("e", "stereo-anything", ["eth3d"], {})
    store.add_nodes(rows(1), exp)
    assert store.claim("k000", "me", 30)
    evaluation = {"model_key": "m1", "benchmark": "eth3d", "dataset": "ETH3D", "protocol": "stereo-anything",
                  "metric": "bad1", "value": 3.25, "mean": {"bad1": 3.25, "epe": 0.5, "d1": float("nan")},
                  "images": [{"name": "a", "valid_pixels": 10, "bad1": 2.0}, {"name": "b", "valid_pixels": 5,
                                                                              "bad1": 4.5}],
                  "predictions": {"a": "/runs/x/a.pfm"}}
    assert store.finish("k000", "me", DONE, result={"status": "ok"}, evaluation=evaluation)
    [ev] = store.evaluations()
    assert (ev.value, ev.metrics, ev.n_images) == (3.25, {"bad1": 3.25, "epe": 0.5, "d1": None}, 2)
    assert [(m.image, m.valid_pixels, m.metrics) for m in store.image_metrics(ev.id)] == [
        ("a", 10, {"bad1": 2.0}), ("b", 5, {"bad1": 4.5})]
    assert [(p.image, p.path) for p in store.predictions(ev.id)] == [("a", "/runs/x/a.pfm")]
    assert store.evaluation_values(exp) == [("m1", "eth3d", 3.25)]
    assert store.reset(["k000"]) == 1
    assert store.evaluations() == [] and store.node("k000").state == PENDING


def test_rankings_and_imported_results_round_trip(url):
    store = Store(url)
    exp = store.upsert_experiment("e", "p", ["kitti15"], {})
    entries = [{"dataset": "FSD", "rank": 1, "mean": 1.5, "metrics": {"kitti15": 1.5}}]
    first = store.add_ranking(exp, entries, [])
    assert store.add_ranking(exp, entries, []) == first            # unchanged ranking: no new row
    assert store.ranking(exp).entries == entries
    row = {"name": "IGEV", "kind": "method", "datasets": ["SF"], "metrics": {"kitti15": 5.0}, "source": "paper"}
    assert store.add_imported([row]) == 1 and store.add_imported([row]) == 0
    assert [(r.name, r.metrics) for r in store.imported()] == [("IGEV", {"kitti15": 5.0})]


CLAIMER = r"""
import json, sys, time
from orchestrator.store import Store
url, owner, start, keys = sys.argv[1], sys.argv[2], float(sys.argv[3]), json.loads(sys.argv[4])
store = Store(url)
while time.time() < start:
    time.sleep(0.001)
won = [k for k in keys if store.claim(k, owner, 60, host=owner.split(":")[0])]
print(json.dumps(won))
"""


def test_claims_from_two_hosts_never_overlap(pg_url):
    store = Store(pg_url)
    keys = [r["key"] for r in rows(60)]
    store.add_nodes(rows(60))
    start = time.time() + 4.0   # both processes claim at the same moment, in opposite orders
    procs = [subprocess.Popen([sys.executable, "-c", CLAIMER, pg_url, owner, str(start), json.dumps(order)],
                              stdout=subprocess.PIPE, text=True)
             for owner, order in (("hostA:101:aaaa", keys), ("hostB:202:bbbb", keys[::-1]))]
    won = [set(json.loads(p.communicate(timeout=60)[0])) for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert won[0].isdisjoint(won[1]) and won[0] | won[1] == set(keys)
    owners = {n.key: n.lease_owner for n in store.nodes()}
    assert {k for k, o in owners.items() if o == "hostA:101:aaaa"} == won[0]
    assert all(n.attempts == 1 for n in store.nodes())


OPENER = r"""
import sys, time
from orchestrator.store import Store
start = float(sys.argv[2])
while time.time() < start:
    time.sleep(0.0005)
Store(sys.argv[1]).upsert_experiment("e", "stereo-anything", [], {})
print("ok")
"""


def test_orchestrators_opening_an_empty_database_at_once_create_one_store(pg_url):
    start = time.time() + 4.0
    procs = [subprocess.Popen([sys.executable, "-c", OPENER, pg_url, str(start)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(3)]
    outs = [p.communicate(timeout=60) for p in procs]
    assert [o[0].strip() for o in outs] == ["ok"] * 3, [o[1][-1500:] for o in outs]
    store = Store(pg_url, create=False)
    assert [e.name for e in store.experiments()] == ["e"]
    engine = create_engine(pg_url)
    with engine.connect() as c:
        assert c.execute(text("SELECT count(*) FROM meta")).scalar() == 1
    engine.dispose()


def test_two_orchestrators_on_one_postgresql_store_run_each_node_once(tmp_path, pg_url):
    # a lease longer than the local executor's start-up (its fork server imports torch while the loop waits)
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), slots=1, lease=30.0,
                          extra={"model.args": dict(SMALL_MODEL)})
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "--results", str(tmp_path / "results"),
           "--store", pg_url, "rank", "--quiet", "--json"]
    procs = [subprocess.Popen(cmd, cwd=str(tmp_path), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    store = Store(pg_url, create=False)
    nodes = store.nodes()
    assert len(nodes) == 4 and all(n.state == DONE and n.attempts == 1 for n in nodes), \
        [(n.name, n.state, n.attempts, n.lease_owner) for n in nodes] + [o[1][-3000:] for o in outs]
    for n in nodes:   # one process per node ever started in its run folder
        assert len((run_folder(n.run_dir, tmp_path / "results", n.key) / "attempts.jsonl").read_text().splitlines()) == 1
    owners = {n.lease_owner for n in nodes}   # random tokens (never a pid), one per orchestrator at most
    assert 1 <= len(owners) <= 2 and all(len(o) == 32 and int(o, 16) >= 0 for o in owners)
    rankings = [json.loads(o[0])["entries"] for o in outs]
    assert rankings[0] == rankings[1] and [e["dataset"] for e in rankings[0]] == ["alpha"]
