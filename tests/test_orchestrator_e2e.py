"""End to end through the command line: rank → mix → export twice (the second run trains nothing), SIGKILL of
the orchestrator in the middle of a training (the restart resumes it and exports the same numbers), and the
real sample data under subset."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import main
from orchestrator.store import DONE, Store

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

pytestmark = pytest.mark.timeout(400)
REPO = Path(__file__).resolve().parents[1]


def _export(cfg: Path, capsys) -> dict:
    capsys.readouterr()
    assert main(["--config", str(cfg), "export", "--format", "json"]) == 0
    return json.loads(capsys.readouterr().out)


def _attempt_lines(base: Path) -> int:
    return sum(len(p.read_text().splitlines()) for p in (base / "results" / "runs").glob("*/attempts.jsonl"))


def _values(table: dict) -> list:
    return [(r["name"], r["kind"], r["datasets"], r["k"], r["metrics"], r["mean"], r["rank"], r["node"])
            for r in table["rows"]]


def test_rank_mix_export_twice_second_run_trains_nothing(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path)
    assert main(["--config", str(cfg), "mix", "--up-to", "2", "--quiet", "--json"]) == 0   # plans rank first
    out = json.loads(capsys.readouterr().out)
    ranked = [e["dataset"] for e in out["ranking"]]
    assert sorted(ranked) == ["alpha", "beta"]
    assert [m["datasets"] for m in out["mixes"]] == [ranked[:1], ranked[:2]]
    first = _export(cfg, capsys)
    assert first["experiment"] == "tiny" and first["benchmarks"] == ["eth3d", "middlebury"]
    kinds = [r["kind"] for r in first["rows"]]
    assert kinds == ["baseline", "single", "single", "mix", "mix"]
    singles = [r for r in first["rows"] if r["kind"] == "single"]
    assert [r["rank"] for r in singles] == [1, 2] and [r["name"] for r in singles] == ranked
    for r in first["rows"]:
        assert set(r["metrics"]) == {"eth3d", "middlebury"} and all(0 <= v <= 100 for v in r["metrics"].values())
        assert r["mean"] == pytest.approx(sum(r["metrics"].values()) / 2)
    mixes = [r for r in first["rows"] if r["kind"] == "mix"]
    assert [(m["k"], m["datasets"]) for m in mixes] == [(1, ranked[:1]), (2, ranked[:2])]
    store = Store(f"sqlite:///{(tmp_path / 'results' / 'experiments.db').resolve()}")
    # the evaluation stored for a row equals the job's own result file (the store records, never recomputes)
    ev = store.evaluations(model_keys=[singles[0]["node"]])
    assert {e.benchmark: e.value for e in ev} == singles[0]["metrics"]
    for e in ev:
        job = json.loads((tmp_path / "results" / "runs" / e.node_key / "result.json").read_text())
        assert job["outputs"]["evaluation"]["value"] == e.value
        assert [im.image for im in store.image_metrics(e.id)] == ["0_l", "1_l", "2_l"]   # the list's sample names
    attempts = _attempt_lines(tmp_path)
    assert attempts == 15
    started = time.monotonic()
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    assert main(["--config", str(cfg), "mix", "--up-to", "2", "--quiet"]) == 0
    assert time.monotonic() - started < 30
    assert _attempt_lines(tmp_path) == attempts                  # nothing ran again
    assert _values(_export(cfg, capsys)) == _values(first)
    csv = (capsys.readouterr(), main(["--config", str(cfg), "export"]), capsys.readouterr().out)[2]
    assert csv.splitlines()[0].startswith("name,kind,datasets,k,rank,mean,node,benchmark,dataset,protocol,headline")
    assert len(csv.splitlines()) == 1 + 5 * 2                  # a line per result row and benchmark
    assert main(["--config", str(cfg), "status", "--json"]) == 0
    status = json.loads(capsys.readouterr().out)
    assert status["counts"] == {"done": 15}
    node = singles[0]["node"]
    assert main(["--config", str(cfg), "logs", node[:8]]) == 0
    assert main(["--config", str(cfg), "mix", "--up-to", "3", "--quiet"]) == 2   # more than ranked
    before = time.time()
    assert main(["--config", str(cfg), "rank", "--quiet", "--rerun", "eval:SF@eth3d"]) == 0
    again = [n.name for n in store.nodes() if n.started_at > before]
    assert again == ["eval:SF@eth3d"]                                            # exactly that node again
    assert _values(_export(cfg, capsys)) == _values(first)
    # a lost store is rebuilt from the run folders: same keys, same folders, nothing runs again
    lines = _attempt_lines(tmp_path)
    store.close()
    for path in (tmp_path / "results").glob("experiments.db*"):
        path.unlink()
    assert main(["--config", str(cfg), "mix", "--up-to", "2", "--quiet"]) == 0
    assert _attempt_lines(tmp_path) == lines
    assert _values(_export(cfg, capsys)) == _values(first)


def _kill_experiment(base: Path) -> Path:
    return tiny_experiment(base, train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=40, checkpoint_every=8,
                           lease=2.0, slots=1)


def test_sigkill_mid_training_resumes_and_exports_the_same(tmp_path, capsys):
    cfg = _kill_experiment(tmp_path / "killed")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "rank", "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs = tmp_path / "killed" / "results" / "runs"
    victim = None
    deadline = time.monotonic() + 180
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        for log in runs.glob("*/log.jsonl"):
            lines = log.read_text().splitlines()
            if lines and list(log.parent.glob("*.pt")) and json.loads(lines[-1]).get("iter", 0) >= 12 \
                    and not (log.parent / "final.pt").exists():
                victim = log.parent
                break
        time.sleep(0.02)
    assert victim is not None, "no training reached a checkpoint before the deadline"
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    time.sleep(0.5)
    assert not (victim / "final.pt").exists()                    # the job died with its orchestrator
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    attempts = [json.loads(line) for line in (victim / "attempts.jsonl").read_text().splitlines()]
    assert len(attempts) == 2 and attempts[1]["checkpoints"]      # resumed from a checkpoint, not from scratch
    store = Store(f"sqlite:///{(tmp_path / 'killed' / 'results' / 'experiments.db').resolve()}")
    assert all(n.state == DONE for n in store.nodes())
    assert store.node(victim.name).attempts == 2
    assert all(n.attempts == 1 for n in store.nodes() if n.key != victim.name)
    killed = _export(cfg, capsys)
    clean_cfg = _kill_experiment(tmp_path / "clean")
    clean_cfg.write_text(clean_cfg.read_text().replace(str(tmp_path / "clean" / "data"),
                                                       str(tmp_path / "killed" / "data")))
    assert main(["--config", str(clean_cfg), "rank", "--quiet"]) == 0
    assert _values(_export(clean_cfg, capsys)) == _values(killed)


def test_real_samples_rank_mix_status_export(shared_data, tmp_path, capsys):
    def real(name, label, fmt, root, **extra):
        return {"name": name, "label": label, "format": fmt, "root": str(shared_data / root), **extra}
    sched = {"iters": 2, "batch_size": 1, "crop": [64, 128], "checkpoint_every": 1, "args": {"workers": 0}}
    config = {
        "experiment": "real-subset", "model": {"name": "corr2d-s"},
        "pretrain": {"label": "SF", "dataset": real("SceneFlow", "SF", "sceneflow", "SceneFlow")},
        "train": [real("SceneFlow-train", "SFT", "sceneflow", "SceneFlow")],
        "benchmarks": [real("KITTI2015", "K15", "kitti15", "KITTI2015", benchmark="kitti15",
                            options={"subset": True}),
                       real("MiddEval3", "Midd", "middlebury", "MiddEval3", benchmark="middlebury",
                            options={"subset": True, "resolution": "Q"})],
        "schedule": {"pretrain": sched, "finetune": sched, "mix": sched},
        "executor": {"gpus": 0, "slots": 2, "threads": 1, "lease_seconds": 5}, "results": "results"}
    cfg = tmp_path / "real.yaml"
    cfg.write_text(yaml.safe_dump(config))
    assert main(["--config", str(cfg), "mix", "--up-to", "1", "--quiet"]) == 0
    table = _export(cfg, capsys)
    assert [r["kind"] for r in table["rows"]] == ["baseline", "single", "mix"]
    for r in table["rows"]:
        assert set(r["metrics"]) == {"kitti15", "middlebury"}
        assert all(v is not None and 0 <= v <= 100 for v in r["metrics"].values())
    assert table["rows"][1]["rank"] == 1 and table["rows"][2]["datasets"] == ["SceneFlow-train"]
    store = Store(f"sqlite:///{(tmp_path / 'results' / 'experiments.db').resolve()}")
    names = {e.benchmark: [im.image for im in store.image_metrics(e.id)] for e in store.evaluations()}
    assert names["kitti15"] == ["000046_10"] and names["middlebury"] == ["Motorcycle"]
    assert main(["--config", str(cfg), "status", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["counts"] == {"done": 9}
