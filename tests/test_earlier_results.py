"""Old results stay visible (issue 18.4, 19.1): a user's store made by a released program, opened by this one with
the same configuration and the same files.

- The previous release (ca3bff3, mtime fingerprints) and 3ae9798: every node is moved to the key this program
  derives (the inputs are proven equal: the same files with the same mtimes), so `export` and `rank` find all
  results and run nothing.
- Before the model renames (42ccf09): the computation changed, nothing is moved; `status`, `export` and `report`
  say how many results belong to an earlier plan and which program made them, `export --all` exports them.
- The previous release's store with the data copied since (new mtimes): not provable, an earlier plan too.

The stores are tests/fixtures/stores/ (README there); the demo corpus is rendered again (deterministic: the same
bytes) and given the mtimes the run saw."""
from __future__ import annotations

import json
import os
import shutil
import sqlite3
from pathlib import Path

import pytest
import yaml
from sqlalchemy import text

from test_postgres_store import pg_url  # noqa: F401  (fixture: a fresh PostgreSQL schema per test)

from orchestrator.cli import main
from orchestrator.store import DONE, Store

FIXTURES = Path(__file__).parent / "fixtures" / "stores"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> Path:
    from orchestrator.demo.corpus import build_demo_corpus
    root = tmp_path_factory.mktemp("rendered") / "demo-data"
    build_demo_corpus(root, quick=True)
    return root


def users_store(tmp_path: Path, corpus: Path, stem: str, *, keep_mtimes: bool = True) -> tuple[Path, Path]:
    """(configuration, results folder) of fixture `stem` as its user has them: the store, and the data where the
    configuration says (here: a copy of the rendered corpus, with the run's mtimes unless `keep_mtimes` is off)."""
    listed = json.loads((FIXTURES / f"{stem}.data.json").read_text())
    data = tmp_path / "demo-data"
    shutil.copytree(corpus, data)
    for rel, (size, mtime) in listed["files"].items():
        assert (data / rel).stat().st_size == size, rel     # the same corpus the released program rendered
        if keep_mtimes:
            os.utime(data / rel, ns=(mtime, mtime))
    results = tmp_path / "results"
    results.mkdir()
    shutil.copy(FIXTURES / f"{stem}.db", results / "experiments.db")
    config = tmp_path / "demo.yaml"
    config.write_text((FIXTURES / f"{stem}.yaml").read_text().replace(listed["demo_data"], str(data)))
    return config, results


def stored_values(stem: str) -> dict[tuple[str, str], float]:
    """{(trained row's node name, benchmark): headline value} as the released program stored them."""
    with sqlite3.connect(FIXTURES / f"{stem}.db") as con:
        return {(name, bench): value for name, bench, value in con.execute(
            "SELECT m.name, e.benchmark, e.value FROM evaluations e JOIN nodes m ON m.key = e.model_key")}


def run(capsys, config: Path, results: Path, *args: str) -> tuple[int, str, str]:
    code = main(["--config", str(config), "--results", str(results), *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def _node_name(row: dict, config: Path) -> str:
    import yaml
    raw = yaml.safe_load(config.read_text())
    if row["kind"] == "baseline":
        return f"pretrain:{raw['pretrain']['label']}"
    if row["kind"] == "single":
        return "finetune:" + next(d["label"] for d in raw["train"] if d["name"] == row["name"])
    return f"mix:{row['k']}"


@pytest.mark.parametrize("stem", ["schema2-ca3bff3", "schema1-attempts-3ae9798"])
def test_a_released_store_is_moved_to_the_current_keys(stem, tmp_path, corpus, capsys):
    config, results = users_store(tmp_path, corpus, stem)
    code, out, err = run(capsys, config, results, "export", "--json")
    assert code == 0 and "earlier plan" not in err
    rows = [r for r in json.loads(out)["rows"] if r["kind"] != "imported"]
    released = stored_values(stem)
    assert len(rows) == 13 and len(released) == 52               # SF, 11 fine-tunes, MIX 1; 4 benchmarks each
    for row in rows:
        name = _node_name(row, config)
        assert row["metrics"] == {b: pytest.approx(released[(name, b)]) for b in row["metrics"]}, name
    store = Store(f"sqlite:///{results / 'experiments.db'}")
    assert len(store.rekeyed()) == 65 and {r.scheme for r in store.rekeyed()} == {"mtime-fingerprints"}
    assert store.earlier_candidates() == 0 and store.counts() == {DONE: 65}
    store.close()
    code, out, err = run(capsys, config, results, "rank", "--json")    # the current plan finds every node done
    assert code == 0 and "(0 run now)" in err
    code, out, err = run(capsys, config, results, "mix", "--up-to", "1", "--no-run", "--json")
    assert code == 0 and "(0 run now)" in err


def test_a_store_from_before_the_renames_is_an_earlier_plan(tmp_path, corpus, capsys):
    stem = "schema1-42ccf09"
    config, results = users_store(tmp_path, corpus, stem)
    note = "52 results in this store belong to an earlier plan (program version 42ccf09)"
    code, out, err = run(capsys, config, results, "export", "--json")
    assert code == 0 and note in err
    assert all(v is None for r in json.loads(out)["rows"] for v in r["metrics"].values())   # the current plan's
    code, out, err = run(capsys, config, results, "export", "--all", "--json")
    rows = json.loads(out)["rows"]
    earlier = [r for r in rows if r.get("plan") == "earlier (program version 42ccf09)"]
    assert len(earlier) == 13 and all(r["name"].endswith(" (earlier plan, 42ccf09)") for r in earlier)
    released = stored_values(stem)
    with sqlite3.connect(FIXTURES / f"{stem}.db") as con:
        by_key = dict(con.execute("SELECT key, name FROM nodes"))
    for row in earlier:
        assert row["metrics"] == {b: pytest.approx(released[(by_key[row["node"]], b)]) for b in row["metrics"]}
    assert {r["plan"] for r in rows} == {"current", "earlier (program version 42ccf09)"}
    code, out, err = run(capsys, config, results, "status")
    assert code == 0 and note in out
    code, out, err = run(capsys, config, results, "status", "--json")
    assert json.loads(out)["earlier_plan"]["results"] == 52
    code, out, err = run(capsys, config, results, "report", "--no-figures")   # the current plan has no result
    assert code == 2 and "no result on benchmark" in err and note in err
    store = Store(f"sqlite:///{results / 'experiments.db'}")
    assert store.rekeyed() == [] and store.counts() == {DONE: 65}     # nothing moved, nothing lost
    store.close()


def test_data_copied_since_cannot_be_proven_equal(tmp_path, corpus, capsys):
    """The previous release keyed the files' mtimes: after `cp -r` its keys cannot be re-derived, so its results
    are an earlier plan's (and from now on, content fingerprints keep keys through copies)."""
    config, results = users_store(tmp_path, corpus, "schema2-ca3bff3", keep_mtimes=False)
    code, out, err = run(capsys, config, results, "export")
    assert code == 0 and "52 results in this store belong to an earlier plan (program version ca3bff3)" in err


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'experiments.db'}"
    return request.getfixturevalue("pg_url")


def test_rekey_moves_a_node_with_everything_that_names_it(url):
    store = Store(url)
    exp = store.upsert_experiment("e", "stereo-anything", ["eth3d"], {})
    store.add_nodes([{"key": "old-m", "kind": "finetune", "name": "finetune:A", "spec": {}, "deps": [],
                      "role": "single", "label": "A", "datasets": ["A"]},
                     {"key": "old-e", "kind": "evaluate", "name": "eval:A@eth3d", "spec": {"model_node": "old-m"},
                      "deps": ["old-m"], "role": "eval", "label": "A@eth3d"},
                     {"key": "seg", "kind": "segment", "name": "finetune:A@1", "spec": {"segment_of": "old-m",
                      "resume": None, "dataset": {"root": "old-m/x"}}, "deps": [], "role": "segment", "label": "A@1"},
                     {"key": "new-m", "kind": "finetune", "name": "finetune:A", "spec": {}, "deps": [],
                      "role": "single", "label": "A-new"}], exp)
    for key in ("old-m", "old-e"):
        assert store.claim(key, "o", 60)
    assert store.finish("old-m", "o", DONE, result={"outputs": {"checkpoint": "/runs/old-m/final.pt"}})
    assert store.finish("old-e", "o", DONE, evaluation={
        "model_key": "old-m", "benchmark": "eth3d", "dataset": "E", "protocol": "p", "metric": "bad1",
        "value": 2.5, "mean": {"bad1": 2.5}, "images": [{"name": "a", "bad1": 2.5}]})
    store.add_ranking(exp, [{"dataset": "A", "rank": 1, "node": "old-m"}], [], basis={"finetunes": {"A": "old-m"}})
    moved = store.rekey({"old-m": "new-m", "old-e": "new-e", "absent": "x"}, "test-scheme", "content-1")
    assert moved == {"old-m": "new-m", "old-e": "new-e"}       # new-m was pending: the done result takes its place
    assert store.node("old-m") is None and store.node("new-m").state == DONE
    assert store.node("new-m").result["outputs"]["checkpoint"] == "/runs/old-m/final.pt"
    assert store.node("new-e").deps == ["new-m"] and store.node("new-e").key_scheme == "content-1"
    assert store.node("new-e").spec == {"model_node": "new-m"}       # the references in specs follow, whole keys only
    assert store.node("seg").spec == {"segment_of": "new-m", "resume": None, "dataset": {"root": "old-m/x"}}
    [ev] = store.evaluations(model_keys=["new-m"])
    assert ev.node_key == "new-e" and [im.metrics for im in store.image_metrics(ev.id)] == [{"bad1": 2.5}]
    assert {link.node_key: link.label for link in store.links(exp)} == {"new-m": "A", "new-e": "A@eth3d", "seg": "A@1"}
    assert store.ranking(exp).entries[0]["node"] == "new-m" and store.ranking(exp).basis["finetunes"] == {"A": "new-m"}
    assert [a.node_key for a in store.attempts()] == ["new-m", "new-e"]
    assert [(r.old_key, r.new_key, r.scheme) for r in store.rekeyed()] == [("old-m", "new-m", "test-scheme"),
                                                                           ("old-e", "new-e", "test-scheme")]
    assert store.rekey({"new-m": "newer"}, "s", "content-1") == {"new-m": "newer"}
    store.add_nodes([{"key": "run", "kind": "finetune", "name": "x", "spec": {}, "deps": []}])
    assert store.claim("run", "o", 60)
    assert store.rekey({"newer": "run"}, "s", "content-1") == {}   # a running node is never replaced
    with store.engine.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM nodes")).scalar() == 4
    store.close()


def _rewrite_everywhere(db: Path, mapping: dict[str, str]) -> int:
    """Replace each key of `mapping` by its value wherever it is a whole value in every text column of every table
    of the SQLite store `db` (a column's value, or a string in its JSON: whatever the column means); key schemes
    back to none, as a store made before they were recorded. Paths (run folders, checkpoints) are left as they are,
    the checkpoints' own records of them with them. Returns the rows changed."""
    changed = 0
    with sqlite3.connect(db) as con:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        for table in tables:
            columns = [r[1] for r in con.execute(f"PRAGMA table_info({table})")]
            for rowid, *values in con.execute(f"SELECT rowid, {', '.join(columns)} FROM {table}").fetchall():
                new = list(values)
                for i, value in enumerate(values):
                    if isinstance(value, str):
                        if value in mapping:
                            new[i] = mapping[value]
                            continue
                        for a, b in mapping.items():
                            new[i] = new[i].replace(f'"{a}"', f'"{b}"')
                if new != values:
                    sets = ", ".join(f"{c} = ?" for c in columns)
                    con.execute(f"UPDATE {table} SET {sets} WHERE rowid = ?", [*new, rowid])
                    changed += 1
        con.execute("UPDATE nodes SET key_scheme = NULL")
    return changed


@pytest.mark.slow
def test_a_paused_fine_tune_is_rekeyed_with_its_segments_and_their_curve(tmp_path, capsys):
    """A fine-tune evaluated at half its schedule (`evaluation: {at: [0.5, 1.0]}`) stored under the earlier keys
    (the previous release's derivation of the same plan): its segments and their evaluations move with it,
    their `segment_of`/`resume`/`model_node` follow, the learning curve keeps its intermediate points and `rank`
    runs nothing."""
    import sys
    import pandas as pd
    sys.path.insert(0, str(Path(__file__).parent))
    from orchestrator_data import tiny_experiment
    from orchestrator.config import load_config
    from orchestrator.planning.earlier import SCHEMES, earlier_keys
    from orchestrator.planning.plan import Planner
    from orchestrator.planning.segments import SEGMENT
    path = tiny_experiment(tmp_path, iters=4, train=("alpha", "beta"), name="paused",
                           extra={"evaluation": {"at": [0.5, 1.0]}})
    results = tmp_path / "r"
    code, out, err = run(capsys, path, results, "rank", "--quiet", "--json")
    assert code == 0, err
    first = json.loads(out)
    before = pd.read_csv(_curves(capsys, path, results, tmp_path / "before.csv"))
    assert sorted(set(before["iteration"])) == [2, 4] and len(before) == 2 * 2 * 2   # datasets x iterations x benchmarks

    config = load_config(path)
    plan, _, _ = Planner(config).rank_plan()
    segments = {n.key for n in plan if n.kind == SEGMENT}
    assert len(segments) == 2
    current_to_earlier = {new: old for old, new in earlier_keys(config, plan, SCHEMES[0],
                                                                list(plan.nodes)).items()}
    # the datasets' mtime fingerprints differ from their content ones: the segments move, and more
    assert segments <= set(current_to_earlier) and len(current_to_earlier) > len(segments)
    db = results / "experiments.db"
    assert _rewrite_everywhere(db, current_to_earlier) > 0
    with sqlite3.connect(db) as con:
        stored = {k for (k,) in con.execute("SELECT key FROM nodes")}
    assert not stored & set(current_to_earlier) and set(current_to_earlier.values()) <= stored

    after = pd.read_csv(_curves(capsys, path, results, tmp_path / "after.csv"))   # the first planning command
    store = Store(f"sqlite:///{db}", create=False)
    try:
        for key in segments:
            node = store.node(key)
            assert node is not None and node.state == DONE and node.key_scheme is not None
            assert node.spec["segment_of"] in plan.nodes and node.spec["segment_of"] == plan.nodes[key].spec["segment_of"]
            assert node.spec["resume"] == plan.nodes[key].spec["resume"]
            assert sorted(node.deps) == sorted(plan.nodes[key].deps)
        for n in plan:
            stored_node = store.node(n.key)
            assert stored_node is not None and stored_node.state == DONE, n.name
            for field in ("segment_of", "resume", "model_node"):
                assert stored_node.spec.get(field) == n.spec.get(field), (n.name, field)
            assert sorted(stored_node.deps) == sorted(n.deps), n.name
        assert not any(store.node(old) for old in current_to_earlier.values())
    finally:
        store.close()
    columns = ["dataset", "iteration", "benchmark", "value"]
    assert (after[columns].sort_values(columns).reset_index(drop=True)
            .equals(before[columns].sort_values(columns).reset_index(drop=True)))
    assert sorted(set(after["node"])) == sorted(set(before["node"]))   # the current keys again

    with sqlite3.connect(db) as con:
        attempts = con.execute("SELECT count(*) FROM attempts").fetchone()[0]
    code, out, err = run(capsys, path, results, "rank", "--json")
    assert code == 0, err
    assert f"{len(plan)}/{len(plan)} nodes done (0 run now)" in err, err       # nothing trained or evaluated again
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT count(*) FROM attempts").fetchone()[0] == attempts
        assert {k for (k,) in con.execute("SELECT key FROM nodes")} == set(plan.nodes)
    assert {e["node"] for e in json.loads(out)["entries"]} == {e["node"] for e in first["entries"]}


def _curves(capsys, config: Path, results: Path, out: Path) -> Path:
    code, _, err = run(capsys, config, results, "export", "--curves", "--out", str(out))
    assert code == 0, err
    return out


@pytest.mark.slow
@pytest.mark.parametrize("first", ["export", "rank"])
def test_a_halving_store_under_earlier_keys_keeps_its_pauses_and_continues_them(tmp_path, capsys, first):
    """`rank --budget halving` stored under the earlier keys: the paused fine-tunes' segments are not in the plan
    of `export --curves` or of a full `rank`, yet the first such command (either) moves them (and their
    evaluations) to the keys derived from the planned fine-tunes, the curves keep the points at the pause, and
    `rank` continues the stopped runs from their segments instead of training them again."""
    import sys
    import pandas as pd
    sys.path.insert(0, str(Path(__file__).parent))
    from orchestrator_data import tiny_experiment
    from orchestrator.config import load_config
    from orchestrator.planning.earlier import SCHEMES, earlier_keys
    from orchestrator.planning.plan import plan_rank
    from orchestrator.planning.segments import SEGMENT
    from orchestrator.results.budget import rungs
    path = tiny_experiment(tmp_path, iters=4, train=("alpha", "beta", "gamma"), name="halved")
    data = yaml.safe_load(path.read_text())
    for b in data["benchmarks"]:    # the end-point error: it moves with every iteration
        b["metric"] = "epe"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    results = tmp_path / "r"
    code, out, err = run(capsys, path, results, "rank", "--budget", "halving", "--keep", "1", "--eta", "100",
                         "--quiet", "--json")
    assert code == 0, err
    before = pd.read_csv(_curves(capsys, path, results, tmp_path / "before.csv"))
    assert sorted(set(before["iteration"])) == [1, 4] and len(before[before["iteration"] == 1]) == 3 * 2

    config = load_config(path)
    _, plan, _, singles = plan_rank(config, rungs(config, 100))        # the halving's plan: its segments in it
    segments = {n.key: n for n in plan if n.kind == SEGMENT}
    assert len(segments) == 3
    current_to_earlier = {new: old for old, new in earlier_keys(config, plan, SCHEMES[0], list(plan.nodes)).items()}
    assert set(segments) <= set(current_to_earlier)
    db = results / "experiments.db"
    assert _rewrite_everywhere(db, current_to_earlier) > 0
    with sqlite3.connect(db) as con:
        attempts = dict(con.execute("SELECT node_key, count(*) FROM attempts GROUP BY node_key").fetchall())
    assert not set(attempts) & set(current_to_earlier)

    if first == "export":           # planned without the pauses
        after = pd.read_csv(_curves(capsys, path, results, tmp_path / "after.csv"))
        columns = ["dataset", "iteration", "benchmark", "value", "node"]
        assert (after[columns].sort_values(columns).reset_index(drop=True)
                .equals(before[columns].sort_values(columns).reset_index(drop=True)))   # the same points, current keys
    else:
        ranked = run(capsys, path, results, "rank", "--json")
        assert ranked[0] == 0, ranked[2]
        after = pd.read_csv(_curves(capsys, path, results, tmp_path / "after.csv"))
        at_pause = ["dataset", "benchmark", "value", "node"]
        assert (after[after["iteration"] == 1][at_pause].sort_values(at_pause).reset_index(drop=True)
                .equals(before[before["iteration"] == 1][at_pause].sort_values(at_pause).reset_index(drop=True)))
    store = Store(f"sqlite:///{db}", create=False)
    try:
        for key, seg in segments.items():
            node = store.node(key)
            assert node is not None and node.state == DONE, seg.name
            assert node.spec["segment_of"] == seg.spec["segment_of"] and node.deps == seg.deps
    finally:
        store.close()

    code, out, err = run(capsys, path, results, "rank", "--json")
    assert code == 0, err
    with sqlite3.connect(db) as con:
        now = dict(con.execute("SELECT node_key, count(*) FROM attempts GROUP BY node_key").fetchall())
        spec = {k: json.loads(s) for k, s in con.execute("SELECT key, spec FROM nodes")}
    for key in segments:               # each pause trained once, under its earlier key, before the move
        assert now[key] == attempts[current_to_earlier[key]]
    for name, node in singles.items():  # every fine-tune finished, continuing its segment
        assert spec[node.key]["resume"] == next(k for k, s in segments.items() if s.spec["segment_of"] == node.key)
    assert len(json.loads(out)["entries"]) == 3
