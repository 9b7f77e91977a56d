"""The store: claims and leases, outcomes with evaluations, imported rows, schema version checks."""
from __future__ import annotations

import multiprocessing as mp
import sqlite3
import time

import pytest

from orchestrator.store import DONE, FAILED, PENDING, RUNNING, SCHEMA_VERSION, Store, StoreError


def _store(tmp_path) -> Store:
    return Store(f"sqlite:///{tmp_path / 'experiments.db'}")


def _node(key: str, kind: str = "finetune", deps=()) -> dict:
    return {"key": key, "kind": kind, "name": f"{kind}:{key}", "spec": {"kind": kind}, "deps": list(deps)}


def test_claim_is_exclusive_and_expired_lease_is_reclaimed(tmp_path):
    store = _store(tmp_path)
    store.add_nodes([_node("a"), _node("b")])
    assert store.claim("a", "one", lease_seconds=0.3)
    assert not store.claim("a", "two", lease_seconds=0.3)       # live lease
    assert store.heartbeat(["a"], "one", 0.3) == {"a"}
    assert store.heartbeat(["a"], "two", 0.3) == set()           # not two's lease
    time.sleep(0.4)
    assert store.claim("a", "two", lease_seconds=10)             # expired: taken over
    assert store.node("a").attempts == 2 and store.node("a").lease_owner == "two"
    assert not store.finish("a", "one", DONE)                    # the old owner cannot record any more
    assert store.finish("a", "two", DONE, result={"status": "ok"})
    assert store.node("a").state == DONE
    assert not store.claim("a", "three", lease_seconds=10)       # done nodes are never claimed
    assert store.claim("b", "two", 10)
    store.finish("b", "two", FAILED, error="boom")
    assert not store.claim("b", "one", 10)
    assert store.claim("b", "one", 10, retry_failed=True)


def test_adding_nodes_keeps_state_and_links_rows(tmp_path):
    store = _store(tmp_path)
    exp = store.upsert_experiment("e", "stereo-anything", ["kitti15"], {"x": 1})
    store.add_nodes([dict(_node("m1", "mix"), role="mix", label="MIX 1", k=1, datasets=["A"])], exp)
    store.claim("m1", "o", 10)
    store.finish("m1", "o", DONE)
    store.add_nodes([dict(_node("m1", "mix"), role="mix", label="MIX 1", k=1, datasets=["A"])], exp)
    assert store.node("m1").state == DONE
    # a new node standing for the same row replaces the old link (MIX 1 means one thing)
    store.add_nodes([dict(_node("m1b", "mix"), role="mix", label="MIX 1", k=1, datasets=["B"])], exp)
    assert [link.node_key for link in store.links(exp)] == ["m1b"]
    assert store.upsert_experiment("e", "stereo-anything", ["kitti15"], {"x": 2}) == exp


def test_evaluation_recorded_with_images_in_one_transaction(tmp_path):
    store = _store(tmp_path)
    store.add_nodes([_node("ev", "evaluate")])
    store.claim("ev", "o", 10)
    ev = {"model_key": "m", "benchmark": "kitti15", "dataset": "K15", "protocol": "stereo-anything",
          "metric": "d1", "value": 4.5, "mean": {"d1": 4.5, "epe": float("nan")},
          "images": [{"name": "000000_10", "valid_pixels": 10, "d1": 4.0}, {"name": "000001_10", "d1": 5.0}],
          "predictions": {"000000_10": "/p/000000_10.pfm"}}
    assert store.finish("ev", "o", DONE, evaluation=ev)
    [row] = store.evaluations(model_keys=["m"])
    assert (row.benchmark, row.value, row.n_images, row.metrics["epe"]) == ("kitti15", 4.5, 2, None)
    assert [im.metrics["d1"] for im in store.image_metrics(row.id)] == [4.0, 5.0]
    assert [p.path for p in store.predictions(row.id)] == ["/p/000000_10.pfm"]
    assert store.reset(["ev"]) == 1
    assert store.node("ev").state == PENDING and store.evaluations() == []


def test_add_imported_is_idempotent(tmp_path):
    store = _store(tmp_path)
    rows = [{"name": "RAFT-Stereo", "kind": "method", "datasets": [], "metrics": {"kitti12": 4.7, "kitti15": 5.5},
             "source": "paper"},
            {"name": "SF→FSD", "kind": "single", "datasets": ["FSD"], "metrics": {"kitti15": 3.64}, "source": "paper"}]
    assert store.add_imported(rows) == 2
    assert store.add_imported(rows) == 0
    assert [(r.name, r.metrics) for r in store.imported()] == [(r["name"], r["metrics"]) for r in rows]


def test_schema_version_checked(tmp_path):
    path = tmp_path / "experiments.db"
    Store(f"sqlite:///{path}").close()
    with sqlite3.connect(path) as con:
        assert con.execute("select value from meta where key='schema_version'").fetchone()[0] == str(SCHEMA_VERSION)
        con.execute("update meta set value=? where key='schema_version'", (str(SCHEMA_VERSION + 1),))
    with pytest.raises(StoreError, match="newer than this program"):
        Store(f"sqlite:///{path}")
    with sqlite3.connect(path) as con:
        con.execute("update meta set value='0' where key='schema_version'")
    with pytest.raises(StoreError, match="cannot migrate"):
        Store(f"sqlite:///{path}")
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as con:
        con.execute("create table something (x int)")
    with pytest.raises(StoreError, match="not a store of this program"):
        Store(f"sqlite:///{other}")
    with sqlite3.connect(other) as con:  # refused stores are left untouched
        assert [r[0] for r in con.execute("select name from sqlite_master")] == ["something"]


def _claimer(url: str, owner: str, keys: list[str], out) -> None:
    store = Store(url)
    out.put([k for k in keys if store.claim(k, owner, 60)])


def test_two_processes_never_claim_the_same_node(tmp_path):
    url = f"sqlite:///{tmp_path / 'experiments.db'}"
    keys = [f"n{i:03d}" for i in range(60)]
    Store(url).add_nodes([_node(k) for k in keys])
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    procs = [ctx.Process(target=_claimer, args=(url, f"o{i}", keys, out)) for i in range(2)]
    for p in procs:
        p.start()
    got = [out.get(timeout=60) for _ in procs]
    for p in procs:
        p.join(30)
    assert sorted(got[0] + got[1]) == keys and not set(got[0]) & set(got[1])
    assert all(n.state == RUNNING for n in Store(url).nodes())


def _opener(url: str, out) -> None:
    try:
        Store(url).upsert_experiment("e", "stereo-anything", [], {})
        out.put("ok")
    except Exception as exc:  # reported to the parent, which asserts on it
        out.put(repr(exc))


def test_concurrent_first_opens_create_one_consistent_store(tmp_path):
    ctx = mp.get_context("fork")
    for round_ in range(3):
        url = f"sqlite:///{tmp_path / f'new{round_}.db'}"
        out = ctx.Queue()
        procs = [ctx.Process(target=_opener, args=(url, out)) for _ in range(4)]
        for p in procs:
            p.start()
        results = [out.get(timeout=60) for _ in procs]
        for p in procs:
            p.join(30)
        assert results == ["ok"] * 4
        assert [e.name for e in Store(url).experiments()] == ["e"]


def test_a_version_1_store_gains_the_ranking_basis(tmp_path):
    """Stores written before rankings recorded their basis are migrated in place, keeping their rankings."""
    path = tmp_path / "experiments.db"
    store = Store(f"sqlite:///{path}")
    exp = store.upsert_experiment("e", "stereo-anything", ["eth3d"], {})
    old = store.add_ranking(exp, [{"dataset": "a", "rank": 1}], [])
    store.close()
    with sqlite3.connect(path) as con:
        con.execute("alter table rankings drop column basis")
        con.execute("update meta set value='1' where key='schema_version'")
    store = Store(f"sqlite:///{path}")
    assert store.ranking(exp).id == old and store.ranking(exp).basis is None
    basis = {"benchmarks": {"eth3d": {"metric": "epe", "protocol": "igev"}}, "finetunes": {"a": "k"}}
    new = store.add_ranking(exp, [{"dataset": "a", "rank": 1}], [], basis=basis)
    assert new != old and store.ranking(exp).basis == basis
    assert [r.id for r in store.rankings(exp)] == [new, old]
    with sqlite3.connect(path) as con:
        assert con.execute("select value from meta where key='schema_version'").fetchone()[0] == str(SCHEMA_VERSION)


def test_a_repeated_ranking_is_not_stored_twice_when_another_basis_came_between(tmp_path):
    # full, then a halving ranking (the other kind) of the same source, then the same full ranking again: no copy
    store = Store(f"sqlite:///{tmp_path / 'experiments.db'}")
    try:
        exp = store.upsert_experiment("e", "stereo-anything", ["eth3d"], {})
        full = {"benchmarks": {"eth3d": {"metric": "epe", "protocol": "igev"}}, "finetunes": {"a": "k", "b": "j"},
                "strategy": "full", "fractions": {"a": 1.0, "b": 1.0}}
        halving = dict(full, strategy="halving", fractions={"a": 1.0, "b": 0.5})
        entries = [{"dataset": "a", "rank": 1, "mean": 1.0}, {"dataset": "b", "rank": 2, "mean": 2.0}]
        first = store.add_ranking(exp, entries, [], basis=full)
        halved = store.add_ranking(exp, entries, [], basis=halving)
        assert halved != first
        assert store.add_ranking(exp, entries, [], basis=full) == first
        assert [r.id for r in store.rankings(exp)] == [halved, first]
        # other entries with the same basis are a new ranking; the old entries after them are one again
        swapped = [dict(entries[1], rank=1), dict(entries[0], rank=2)]
        second = store.add_ranking(exp, swapped, [], basis=full)
        assert second not in (first, halved)
        third = store.add_ranking(exp, entries, [], basis=full)
        assert third not in (first, halved, second) and store.ranking(exp).id == third
        assert len(store.rankings(exp)) == 4
        assert store.add_ranking(exp, entries, [], basis=full, source="halving") not in (first, halved, second, third)
        # a budgeted ranking of another strategy came between two halving ones: the newest budgeted is that one
        # (it would count), so the halving ranking is stored again
        asha = store.add_ranking(exp, entries, [], basis=dict(halving, strategy="asha"))
        assert store.add_ranking(exp, entries, [], basis=halving) not in (halved, asha)
        assert store.add_ranking(exp, entries, [], basis=full) == third         # budgeted ones between: no copy
    finally:
        store.close()
