"""`rank / mix / demo --dry-run` and `models bench`: the plan and what the store holds, the estimate from stored
step timings, nothing written by a dry run, and bad input refused as without --dry-run."""
from __future__ import annotations

import hashlib
import json
import sqlite3
from pathlib import Path

import pytest
import torch
import yaml

from orchestrator.running import timings
from orchestrator.cli import main
from orchestrator.store import Store
from orchestrator_data import tiny_experiment


def dry(capsys, *argv) -> dict:
    capsys.readouterr()
    code = main([*argv, "--json", "--dry-run"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def fingerprint(db: Path) -> tuple:
    """The store file's bytes and every table's rows (WAL content included through a read of the tables)."""
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
        rows = {t: sorted(map(repr, con.execute(f'SELECT * FROM "{t}"'))) for t in tables}
    finally:
        con.close()
    return hashlib.sha256(db.read_bytes()).hexdigest(), rows


def test_dry_run_without_data_lists_missing_roots_and_counts_the_plan(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta", "gamma"))
    data = yaml.safe_load(cfg.read_text())
    data["train"][1]["root"] = str(tmp_path / "nowhere" / "list.txt")
    data["benchmarks"][0]["root"] = str(tmp_path / "gone" / "list.txt")
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    code = main(["--config", str(cfg), "rank", "--quiet"])          # without --dry-run: refused
    assert code == 2
    out = dry(capsys, "--config", str(cfg), "rank")
    assert [m["dataset"] for m in out["missing_roots"]] == ["beta", "bench1"]
    assert out["kinds"]["pretrain"] == {"nodes": 1, "reused": 0, "to_run": 1, "failed_kept": 0, "blocked": 0}
    assert out["kinds"]["finetune"]["nodes"] == out["kinds"]["finetune"]["to_run"] == 3
    assert out["kinds"]["evaluate"]["to_run"] == (1 + 3) * 2
    assert out["training"]["iterations"] == 2 * 4 and out["training"]["iterations_x_batch"] == 8
    assert out["evaluations"]["to_run"] == 8
    assert not out["store_exists"] and not (tmp_path / "results").exists()   # nothing created
    # the text form lists each missing root on its own line
    capsys.readouterr()
    assert main(["--config", str(cfg), "rank", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert f"train[1].root (line " in text and str(tmp_path / "nowhere" / "list.txt") in text
    assert "orchestrate models bench corr2d-s --device cpu --batch 1 --crop 32x64" in text


def test_dry_run_after_a_run_reuses_everything_and_writes_nothing(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=2)
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    db = tmp_path / "results" / "experiments.db"
    before = fingerprint(db)
    out = dry(capsys, "--config", str(cfg), "rank")
    assert {k: (c["nodes"], c["reused"], c["to_run"]) for k, c in out["kinds"].items()} == \
        {"pretrain": (1, 1, 0), "finetune": (1, 1, 0), "evaluate": (2, 2, 0)}
    assert out["training"]["nodes"] == 0 and out["estimate"]["wall_seconds"] == 0.0
    # mix: the stored ranking is used, so only MIX_1 and its evaluation would run
    mixed = dry(capsys, "--config", str(cfg), "mix", "--up-to", "1")
    assert mixed["kinds"]["mix"] == {"nodes": 1, "reused": 0, "to_run": 1, "failed_kept": 0, "blocked": 0}
    assert mixed["kinds"]["evaluate"]["to_run"] == 1 and mixed["kinds"]["pretrain"]["reused"] == 1
    # --rerun counts the node and what depends on it
    again = dry(capsys, "--config", str(cfg), "rank", "--rerun", "finetune:ALP")
    assert again["kinds"]["finetune"]["to_run"] == 1 and again["kinds"]["evaluate"]["to_run"] == 1
    assert fingerprint(db) == before


def test_estimate_uses_the_closest_stored_measurement(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha", "beta"), benchmarks=(("bench1", "eth3d"),), iters=10,
                          mix_iters=10, slots=2)
    (tmp_path / "results").mkdir()
    store = Store(f"sqlite:///{tmp_path / 'results' / 'experiments.db'}")
    # two measurements: the estimate takes the one nearer to batch 1 x 32x64 and scales it by batch x pixels
    timings.record(store, {"model": "corr2d-s", "model_args": {}, "device": "cpu", "device_name": "test cpu",
                           "batch": 1, "crop": [64, 64], "precision": "fp32", "steps": 3, "train_step_s": 0.5,
                           "eval_s": 0.25})
    timings.record(store, {"model": "corr2d-s", "model_args": {}, "device": "cpu", "device_name": "test cpu",
                           "batch": 8, "crop": [256, 512], "precision": "fp32", "steps": 3, "train_step_s": 9.0,
                           "eval_s": 3.0})
    store.close()
    out = dry(capsys, "--config", str(cfg), "rank")
    (row,) = out["estimate"]["models"]
    assert row["measurement"]["crop"] == [64, 64] and row["measurement"]["batch"] == 1
    step = 0.5 * (32 * 64) / (64 * 64)                       # scaled to the schedule's 32x64
    assert row["train_seconds"] == pytest.approx(step * 10 * 3)   # pretrain + 2 fine-tunes, 10 iterations each
    pair = 0.25 * (64 * 96) / (64 * 64)                      # the benchmark's 3 pairs are 64x96
    assert row["eval_seconds"] == pytest.approx(pair * 3 * 3)     # 3 evaluations of 3 pairs
    # 2 slots: pretrain, then both fine-tunes at once, then the evaluations two by two (the list schedule)
    assert out["estimate"]["wall_seconds"] == pytest.approx(step * 10 + step * 10 + pair * 3 * 2)
    assert out["estimate"]["complete"]


def test_dry_run_with_a_broken_configuration_exits_2_as_without(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    cfg.write_text(cfg.read_text().replace("iters: 2", "iters: -1", 1))
    errors = []
    for extra in ([], ["--dry-run"]):
        capsys.readouterr()
        assert main(["--config", str(cfg), "rank", "--quiet", *extra]) == 2
        errors.append(capsys.readouterr().err)
    assert errors[0] == errors[1] and errors[0].startswith("orchestrate: error: ")
    assert not (tmp_path / "results").exists()


def test_demo_dry_run_renders_nothing(tmp_path, capsys):
    out = dry(capsys, "--results", str(tmp_path / "r"), "demo", "--quick", "--up-to", "2")
    assert out["command"] == "demo" and out["kinds"]["finetune"]["nodes"] == 11 and out["kinds"]["mix"]["nodes"] == 2
    assert len(out["missing_roots"]) == 16 and not (tmp_path / "r").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_models_bench_on_an_absent_device_is_one_line(tmp_path, capsys):
    assert main(["--results", str(tmp_path), "models", "bench", "corr2d-s", "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("orchestrate: error: --device cuda") and not list(tmp_path.iterdir())


def test_models_bench_stores_what_it_measured(tmp_path, capsys):
    capsys.readouterr()
    assert main(["--results", str(tmp_path), "models", "bench", "corr2d-s", "--device", "cpu", "--batch", "1",
                 "--crop", "32x64", "--steps", "1", "--json"]) == 0
    measured = json.loads(capsys.readouterr().out)
    assert measured["train_step_s"] > 0 and measured["eval_s"] > 0
    store = Store(f"sqlite:///{tmp_path / 'experiments.db'}", create=False)
    (row,) = timings.timings(store)
    store.close()
    assert (row.model, row.batch, row.crop, row.precision, row.device) == ("corr2d-s", 1, (32, 64), "fp32", "cpu")
    assert row.train_step_s == measured["train_step_s"] and row.device_name == measured["device_name"]
    assert main(["--results", str(tmp_path), "models", "bench", "corr2d-s", "--crop", "32"]) == 2


def test_a_dry_run_does_not_upgrade_an_older_store(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),))
    db = tmp_path / "results" / "experiments.db"
    db.parent.mkdir()
    Store(f"sqlite:///{db}").close()
    with sqlite3.connect(db) as con:          # as a store written before revision 0005
        con.execute("DROP TABLE step_timings")
        con.execute("UPDATE alembic_version SET version_num = '0004'")
    con.close()
    before = fingerprint(db)
    out = dry(capsys, "--config", str(cfg), "rank")
    assert any("older than this program's" in n for n in out["notes"])
    assert out["store_exists"] and not out["store_read"]
    assert out["kinds"]["pretrain"]["to_run"] == 1 and fingerprint(db) == before
