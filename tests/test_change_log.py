"""The change log (`node_changes`) stays short: a scheduler that finished prunes what it consumed (the newest row is
kept, so numbering goes on), and a reader whose position was pruned away takes a full look instead of missing a
change."""
from __future__ import annotations

from orchestrator.cli import main
from orchestrator.running.states import StateView
from orchestrator.store import DONE, PENDING, RUNNING, Store
from orchestrator_data import tiny_experiment


def _node(key: str) -> dict:
    return {"key": key, "kind": "finetune", "name": f"finetune:{key}", "spec": {}, "deps": []}


def test_a_finished_run_prunes_the_change_log(tmp_path):
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),))
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    nodes = store.nodes()
    assert nodes and all(n.state == DONE for n in nodes)
    # every node was claimed and finished (2 changes each, at least); one row is left, the newest
    assert store.first_change() == store.last_change() >= 2 * len(nodes)
    with store.engine.connect() as conn:
        assert conn.exec_driver_sql("SELECT count(*) FROM node_changes").scalar() == 1
    store.close()


def test_a_reader_behind_the_pruned_log_takes_a_full_look(tmp_path):
    store = Store(f"sqlite:///{tmp_path / 'experiments.db'}")
    store.add_nodes([_node(k) for k in ("a", "b", "c")])
    view = StateView(store, ["a", "b", "c"])
    assert store.claim("a", "other", 60) and store.finish("a", "other", DONE)
    assert store.claim("b", "other", 60)
    seq = store.last_change()
    assert store.prune_changes(seq) == 2                   # three changes: the newest stays
    assert store.first_change() == seq
    view.refresh()
    assert [view.state(k) for k in ("a", "b", "c")] == [DONE, RUNNING, PENDING]
    assert view.seq == seq
    assert store.finish("b", "other", DONE)                # numbering goes on above the kept row
    view.refresh()
    assert view.state("b") == DONE and view.seq == seq + 1
    store.close()
