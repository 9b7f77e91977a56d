"""Metrics and one truth, through the command line on a small store: the headline metric is read from the stored
metrics (changing it re-ranks without evaluating), a ranking records what it ranked by, and rank, mix, export
and report show the results of the current configuration's plan only."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.config import load_config
from orchestrator.store import Store
from orchestrator_data import tiny_experiment

pytestmark = pytest.mark.timeout(400)


def run_json(capsys, cfg: Path, *argv) -> tuple[int, dict]:
    capsys.readouterr()
    rc = main(["--config", str(cfg), *argv])
    out = capsys.readouterr().out
    return rc, json.loads(out) if out.strip() else {}


def attempts(base: Path) -> int:
    return sum(len(p.read_text().splitlines()) for p in (base / "results" / "runs").glob("*/attempts.jsonl"))


def store_of(base: Path) -> Store:
    return Store(f"sqlite:///{(base / 'results' / 'experiments.db').resolve()}")


def report_single_table(cfg: Path, out: Path, *sets) -> dict:
    assert main(["--config", str(cfg), *sets, "report", "--format", "json", "--out", str(out), "--no-figures"]) == 0
    tables = [json.loads(p.read_text()) for p in out.glob("*.json")]
    found = [t for t in tables if t.get("key") == "single"]
    if not found:  # the index holds every table
        found = [t for idx in tables for t in idx.get("tables", []) if t.get("key") == "single"]
    return found[0]


def test_protocol_decides_the_default_headline_metric(tmp_path):
    cfg = tiny_experiment(tmp_path, benchmarks=(("k15", "kitti15"), ("e3d", "eth3d")))
    assert [b.metric for b in load_config(cfg).benchmarks] == ["d1", "bad1"]
    assert [b.metric for b in load_config(cfg, ["protocol=igev"]).benchmarks] == ["bad3", "bad1"]
    assert [b.metric for b in load_config(cfg, ["protocol=igev", "benchmarks.k15.metric=epe"]).benchmarks] == \
        ["epe", "bad1"]


def test_changing_the_metric_reranks_without_evaluating(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta", "gamma"))
    rc, first = run_json(capsys, cfg, "rank", "--quiet", "--json")
    assert rc == 0 and first["basis"]["benchmarks"] == {"eth3d": {"metric": "bad1", "protocol": "stereo-anything"},
                                                        "middlebury": {"metric": "bad2", "protocol": "stereo-anything"}}
    done = attempts(tmp_path)
    epe = ["--set", "benchmarks.bench1.metric=epe", "--set", "benchmarks.bench2.metric=epe"]
    rc, second = run_json(capsys, cfg, *epe, "rank", "--quiet", "--json")
    assert rc == 0 and attempts(tmp_path) == done                    # nothing trained or evaluated again
    assert second["ranking_id"] != first["ranking_id"]
    assert {b["metric"] for b in second["basis"]["benchmarks"].values()} == {"epe"}
    # each value is the evaluation's EPE: the mean of its per-image EPEs as stored
    store = store_of(tmp_path)
    by_node = {e.node_key: e for e in store.evaluations()}
    for entry in second["entries"]:
        for benchmark, value in entry["metrics"].items():
            ev = next(e for e in by_node.values() if e.model_key == entry["node"] and e.benchmark == benchmark)
            per_image = [m.metrics["epe"] for m in store.image_metrics(ev.id)]
            assert value == pytest.approx(float(np.mean(per_image)), rel=1e-6)
            assert value != pytest.approx(ev.metrics["bad1" if benchmark == "eth3d" else "bad2"])
    means = [e["mean"] for e in second["entries"]]
    assert means == sorted(means)
    # the stored ranking records what it ranked by
    stored = store.ranking(store.experiment("tiny").id)
    assert stored.id == second["ranking_id"] and stored.basis == second["basis"]
    # export and report show the same ranks as the ranking of the current configuration
    export = json.loads(_export(capsys, cfg, *epe))
    ranks = {r["name"]: r["rank"] for r in export["rows"] if r["kind"] == "single"}
    assert ranks == {e["dataset"]: e["rank"] for e in second["entries"]}
    single = report_single_table(cfg, tmp_path / "report", *epe)
    shown = [(row["cells"][0]["text"].split("→")[-1], row["cells"][-1]["text"]) for row in single["rows"][1:]]
    assert shown == [(e["dataset"], str(e["rank"])) for e in second["entries"]]
    assert any(f"#{second['ranking_id']}" in note for note in single["notes"])
    assert export["rows"][1]["metrics"] == second["entries"][0]["metrics"]
    # back to the configured metrics: the first ranking's values again, still nothing evaluated
    rc, third = run_json(capsys, cfg, "rank", "--quiet", "--json")
    assert third["entries"] == first["entries"] and attempts(tmp_path) == done


def _export(capsys, cfg: Path, *sets) -> str:
    capsys.readouterr()
    assert main(["--config", str(cfg), *sets, "export", "--format", "json"]) == 0
    return capsys.readouterr().out


def test_mix_checks_its_ranking_against_the_current_finetunes(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    rc, ranked = run_json(capsys, cfg, "rank", "--quiet", "--json")
    assert rc == 0
    longer = ["--set", "schedule.finetune.iters=3"]
    capsys.readouterr()
    before = attempts(tmp_path)
    assert main(["--config", str(cfg), *longer, "mix", "--up-to", "1", "--no-run"]) == 2
    assert "mix --no-run: the stored ranking cannot be used: the fine-tunes of alpha, beta are not the current " \
           "configuration's" in capsys.readouterr().err
    assert attempts(tmp_path) == before                               # refused before anything ran
    rc, mixed = run_json(capsys, cfg, *longer, "mix", "--up-to", "1", "--quiet", "--json")
    assert rc == 0 and mixed["ranking_id"] != ranked["ranking_id"]
    store = store_of(tmp_path)
    new = store.ranking(store.experiment("tiny").id, ranking_id=mixed["ranking_id"])
    finetunes = {n.name: n.key for n in store.nodes() if n.kind == "finetune" and n.spec["schedule"]["iters"] == 3}
    assert sorted(new.basis["finetunes"].values()) == sorted(finetunes.values())
    # the same configuration again: the ranking is current, --no-run is content
    rc, again = run_json(capsys, cfg, *longer, "mix", "--up-to", "1", "--no-run", "--quiet", "--json")
    assert rc == 0 and again["ranking_id"] == mixed["ranking_id"] and again["mixes"] == mixed["mixes"]
    # export and report of the original configuration show only its own fine-tunes (not the 3-iteration ones)
    export = json.loads(_export(capsys, cfg))
    singles = {r["node"]: r["rank"] for r in export["rows"] if r["kind"] == "single"}
    assert singles == {e["node"]: e["rank"] for e in ranked["entries"]}      # its own ranking's ranks
    assert not set(singles) & set(finetunes.values())
    # MIX 1 does not depend on the fine-tunes: it is the same node, drawn from the ranking it was built from
    assert [(r["k"], r["node"]) for r in export["rows"] if r["kind"] == "mix"] == \
        [(1, mixed["mixes"][0]["node"])]


def test_a_ranking_with_failed_datasets_is_reported_and_mix_exits_1(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, benchmarks=(("bench1", "eth3d"),))
    bad = tmp_path / "data" / "beta" / "0_d.pfm"
    stamp = bad.stat()
    bad.write_bytes(b"X" * stamp.st_size)                            # beta's fine-tune fails
    os.utime(bad, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    rc, ranked = run_json(capsys, cfg, "rank", "--quiet", "--json")
    assert rc == 1 and [f["dataset"] for f in ranked["failures"]] == ["beta"]
    capsys.readouterr()
    rc = main(["--config", str(cfg), "mix", "--up-to", "1", "--no-run"])
    err = capsys.readouterr().err
    assert rc == 1
    assert f"mix: beta is not in the ranking {ranked['ranking_id']}: fine-tune failed" in err
    rc, mixed = run_json(capsys, cfg, "mix", "--up-to", "1", "--quiet", "--json")
    assert rc == 1 and mixed["failures"] == ranked["failures"] and [m["datasets"] for m in mixed["mixes"]] == [["alpha"]]
    assert mixed["mixes"][0]["mean"] is not None
    # the data gone from this machine: export still answers from the store, and says it could not plan
    (tmp_path / "data" / "alpha").rename(tmp_path / "alpha-elsewhere")
    capsys.readouterr()
    assert main(["--config", str(cfg), "export", "--format", "json"]) == 0
    captured = capsys.readouterr()
    assert "orchestrate export: warning: cannot plan the configuration here" in captured.err
    rows = json.loads(captured.out)["rows"]
    assert [r["node"] for r in rows if r["kind"] == "mix"] == [mixed["mixes"][0]["node"]]


def test_config_show_status_and_logs_show_the_current_plan_and_a_copied_folder_reads_its_own_runs(tmp_path, capsys):
    """After runs of two configurations in one store, `config show`, `status` and `logs NODE` of the first show
    its plan: the nodes `rank` runs and the mixes of its own ranking, not the newest stored ranking's or
    the other configuration's nodes; run folders are stored relative to the results folder, so a copy of the
    folder reads its own logs."""
    import shutil
    cfg = tiny_experiment(tmp_path, benchmarks=(("bench1", "eth3d"),))
    longer = ["--set", "schedule.finetune.iters=3"]
    rc, ranked = run_json(capsys, cfg, "rank", "--quiet", "--json")
    assert rc == 0
    rc, _ = run_json(capsys, cfg, "status", "--json")
    mine = {n["key"] for n in _["nodes"]}
    assert run_json(capsys, cfg, *longer, "rank", "--quiet", "--json")[0] == 0
    store = store_of(tmp_path)
    assert store.ranking(store.experiment("tiny").id).id != ranked["ranking_id"]   # the newest is the other's
    rc, status = run_json(capsys, cfg, "status", "--json")
    assert rc == 0 and {n["key"] for n in status["nodes"]} == mine and status["other_nodes"] == 2 * 2
    rc, every = run_json(capsys, cfg, "status", "--all", "--json")       # the latest run's nodes
    assert len(every["nodes"]) == len(mine) and len({n["key"] for n in every["nodes"]} - mine) == 4
    rc, shown = run_json(capsys, cfg, "config", "show", "--json")
    planned = {n["key"]: n["name"] for n in shown["nodes"]}
    assert {k for k, name in planned.items() if not name.startswith(("mix:", "eval:MIX"))} == mine
    order = [e["dataset"] for e in ranked["entries"]]
    mixes = {name for name in planned.values() if name.startswith("mix:")}
    assert mixes == {f"mix:{k}" for k in range(1, len(order) + 1)}
    # logs of a name stored twice: the current configuration's node, the other listed
    other = next(n for n in store.nodes() if n.name == "finetune:ALP" and n.key not in mine)
    rc, log = run_json(capsys, cfg, "logs", "finetune:ALP", "--json")
    assert rc == 0 and log["node"] in mine and log["name"] == "finetune:ALP"
    # the store keeps run folders relative to the results folder; a copy reads its own
    assert all(not Path(n.run_dir).is_absolute() for n in store.nodes() if n.run_dir)
    copy = tmp_path / "copy"
    shutil.copytree(tmp_path / "results", copy)
    rc, copied = run_json(capsys, cfg, "--results", str(copy), "logs", log["node"], "--json")
    assert rc == 0 and copied["log"].startswith(str(copy)) and copied["records"] == log["records"]
    assert other.key not in copied["log"]
