"""The scheduler with the local executor on a tiny real experiment: failures, retries, concurrent orchestrators."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.store import DONE, FAILED, Store

sys.path.insert(0, str(Path(__file__).parent))
from orchestrator_data import tiny_experiment  # noqa: E402

pytestmark = pytest.mark.timeout(300)


def _store(base: Path) -> Store:
    return Store(f"sqlite:///{(base / 'results' / 'experiments.db').resolve()}")


def _by_name(store: Store) -> dict:
    return {n.name: n for n in store.nodes()}


def test_a_failing_node_is_stored_others_complete_exit_1_then_retry(tmp_path, capsys):
    cfg = tiny_experiment(tmp_path, benchmarks=(("bench1", "eth3d"),))
    bad = tmp_path / "data" / "beta" / "0_d.pfm"
    good, stamp = bad.read_bytes(), bad.stat()

    def overwrite(data: bytes) -> None:          # same size, mtime put back: same fingerprint, other bytes
        bad.write_bytes(data)
        os.utime(bad, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))

    overwrite(b"X" * len(good))                  # undecodable
    assert main(["--config", str(cfg), "rank", "--quiet", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert [e["dataset"] for e in out["entries"]] == ["alpha"]
    assert out["failures"][0]["dataset"] == "beta" and "0_d.pfm" in out["failures"][0]["reason"]
    nodes = _by_name(_store(tmp_path))
    assert nodes["finetune:BET"].state == FAILED and "0_d.pfm" in nodes["finetune:BET"].error
    assert nodes["eval:BET@eth3d"].state == "pending"            # waits on the failure, never ran
    assert all(nodes[n].state == DONE for n in ("pretrain:SF", "finetune:ALP", "eval:ALP@eth3d", "eval:SF@eth3d"))
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 1   # failed stays failed unless asked
    overwrite(good)
    assert main(["--config", str(cfg), "rank", "--quiet", "--retry-failed", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert [e["dataset"] for e in out["entries"]] == sorted(["alpha", "beta"], key=lambda d: [
        e["mean"] for e in out["entries"] if e["dataset"] == d][0]) and out["failures"] == []
    nodes = _by_name(_store(tmp_path))
    assert nodes["finetune:BET"].attempts == 2 and nodes["finetune:ALP"].attempts == 1


def test_two_orchestrators_at_once_run_each_node_once(tmp_path):
    cfg = tiny_experiment(tmp_path, benchmarks=(("bench1", "eth3d"),), slots=1)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "mix", "--up-to", "2", "--quiet"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in range(2)]
    outs = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1].decode()[-2000:] for o in outs]
    store = _store(tmp_path)
    nodes = store.nodes()
    # pretrain, 2 fine-tunes, 2 mixes, one evaluation of each
    assert len(nodes) == 5 + 5 and all(n.state == DONE for n in nodes)
    assert all(n.attempts == 1 for n in nodes)
    runs = tmp_path / "results" / "runs"
    for n in nodes:   # every run folder saw exactly one job start
        assert len((runs / n.key / "attempts.jsonl").read_text().splitlines()) == 1


TRAIN_SCRIPT = """
import sys, pathlib
train_list, out, iters = sys.argv[1], pathlib.Path(sys.argv[2]), int(sys.argv[3])
lines = [l.split() for l in open(train_list) if l.strip()]
assert all(len(parts) == 3 for parts in lines)
(out / "model.pt").write_text(f"{len(lines)} samples {iters} iters")
"""
PREDICT_SCRIPT = """
import sys, pathlib
import numpy as np
from stereo.io import read_image, write_pfm
images, pred_dir, value = sys.argv[1], pathlib.Path(sys.argv[2]), float(sys.argv[3])
for line in open(images):
    name, left, right = line.split()
    h, w = read_image(left).shape[:2]
    write_pfm(pred_dir / f"{name}.pfm", np.full((h, w), value, np.float32))
"""


def test_external_trainer_nodes_are_scored_by_our_evaluator(tmp_path, capsys):
    (tmp_path / "train.py").write_text(TRAIN_SCRIPT)
    (tmp_path / "predict.py").write_text(PREDICT_SCRIPT)
    # bench1's ground truth is a constant 5 px (tiny_experiment: disparity 2 + index % 4, bench1 is the 4th set)
    model = {"name": "external-net",
             "train_command": [sys.executable, str(tmp_path / "train.py"), "{train_list}", "{out}", "{iters}"],
             "predict_command": [sys.executable, str(tmp_path / "predict.py"), "{images_list}", "{pred_dir}", "5"]}
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), extra={"model": model})
    assert main(["--config", str(cfg), "rank", "--quiet", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["entries"][0]["metrics"] == {"eth3d": 0.0} and out["baseline"]["metrics"] == {"eth3d": 0.0}
    nodes = _by_name(_store(tmp_path))
    ckpt = Path(nodes["finetune:ALP"].result["outputs"]["checkpoint"])
    assert ckpt.read_text() == "3 samples 2 iters"


def test_ctrl_c_marks_running_nodes_interrupted_and_they_resume(tmp_path):
    cfg = tiny_experiment(tmp_path, train=("alpha",), benchmarks=(("bench1", "eth3d"),), iters=40,
                          checkpoint_every=8, slots=1)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    cmd = [sys.executable, "-m", "orchestrator", "--config", str(cfg), "rank", "--quiet"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs = tmp_path / "results" / "runs"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and proc.poll() is None and not list(runs.glob("*/last.pt")) \
            and not list(runs.glob("*/*.pt")):
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()[-2000:]
    nodes = _by_name(_store(tmp_path))
    assert nodes["pretrain:SF"].state == "interrupted" and "interrupted" in err.decode()
    assert not list(runs.glob("*/result.json"))
    assert main(["--config", str(cfg), "rank", "--quiet"]) == 0
    nodes = _by_name(_store(tmp_path))
    assert all(n.state == DONE for n in nodes.values()) and nodes["pretrain:SF"].attempts == 2
